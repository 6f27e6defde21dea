"""What the bus services (agent, fusion, sim, mission) share: logging, a stop flag set by SIGTERM/SIGINT
(so ``close`` runs and the liveliness tokens vanish at once), the node, the diagnostics queryable with the
node's drop counters, and the ready file the launcher waits for."""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from goalvlm.bus import Node, key_diag
from goalvlm.config import GoalVLMConfig
from goalvlm.messages import Event
from goalvlm.runtime.settings import RuntimeSettings


def configure_logging(level: str, service: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s", force=True)
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per model call drowns the service's own


def stop_on_signals() -> threading.Event:
    """A flag set by SIGTERM / SIGINT (main thread only)."""
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
    return stop


def open_node(cfg: GoalVLMConfig, service: str, node_id: int | str) -> Node:
    return Node.from_config(cfg.bus, service, node_id, connect_timeout_s=30.0)


def serve_diag(node: Node, service: str, node_id: int | str, status: Callable[[], dict[str, Any]]) -> None:
    """``goalvlm/<m>/diag/<service>/<id>``: an ``info`` Event with the drop counters and ``status()``."""

    def answer(_params: dict[str, str]) -> Event:
        payload: dict[str, Any] = {"drops": node.drops.stats(), "drops_total": node.drops.total()}
        payload.update(status())
        return Event(kind="info", source=f"{service}/{node_id}", payload=payload)

    node.serve(key_diag(node.mission, service, node_id), answer)


def mark_ready(rt: RuntimeSettings) -> None:
    if rt.ready_file:
        path = Path(rt.ready_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("ready\n")
