"""``goalvlm eval --executor ray``: episodes as Ray tasks, on a Ray started for the run or on a cluster.

The nodes of a cluster may not share the run folder's filesystem, so a task writes nothing: it returns its
episode's record (with the environment of the node that ran it: a cluster's nodes can differ) and picture,
and the driver writes them into the folder, which is then the same whichever executor ran it."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from goalvlm.cli_args import CliError, one_line
from goalvlm.evaluation.store import RunStore, atomic_write_bytes

CLIENT_SCHEME = "ray://"
REACH_TIMEOUT_S = 5.0
# episodes return kilobytes: the object store needs no share of the machine's memory
LOCAL_OBJECT_STORE_BYTES = 128 * 1024**2


def parse_address(text: str) -> str:
    """A ``--address``: ``HOST:PORT`` of a cluster's head (its GCS) or ``ray://HOST:PORT`` (Ray Client)."""
    rest = text[len(CLIENT_SCHEME) :] if text.startswith(CLIENT_SCHEME) else text
    try:
        parts = urlsplit(f"//{rest}")
        port = parts.port
    except ValueError:
        port = None
    if not rest or port is None or not parts.hostname or parts.path or parts.query or parts.username:
        raise ValueError(f"{text!r} is not HOST:PORT or ray://HOST:PORT")
    if not 1 <= port <= 65535:
        raise ValueError(f"{text!r}: the port must be 1-65535")
    return text


def host_port(address: str) -> tuple[str, int]:
    parts = urlsplit("//" + address.removeprefix(CLIENT_SCHEME))
    return parts.hostname or "", int(parts.port or 0)


def check_reachable(address: str, timeout_s: float = REACH_TIMEOUT_S) -> None:
    """Refuse an address nothing answers at: Ray itself retries an unreachable head for minutes."""
    host, port = host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise CliError(f"--address {address}: no Ray cluster answers there ({why})") from None


def import_ray(local: bool):
    """The ``ray`` module, or one line naming the extra. Ray reads these settings when it is imported: no usage
    reports (the station reaches no outside service); and a Ray started for this run alone stays on loopback
    (Ray otherwise binds and dials the host's network address), with token authentication asked for
    explicitly (Ray warns when it picks that itself)."""
    from goalvlm.extras import MissingExtra, import_optional

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if local:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    try:
        return import_optional("ray", "cluster")
    except MissingExtra as exc:
        raise CliError(str(exc)) from None


def start(ray: Any, address: str | None, cpus: int) -> None:
    """Connect to the cluster at ``address``, or start a Ray of ``cpus`` CPUs for this run."""
    try:
        if address is None:
            ray.init(
                address="local",
                num_cpus=cpus,
                include_dashboard=False,
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                logging_level=logging.WARNING,
            )
        else:
            ray.init(address=address, logging_level=logging.WARNING)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError ... for one bad start
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise CliError(f"cannot start on {where}: {one_line(exc)[:300]}", 1) from None


def goalvlm_environment() -> dict[str, str]:
    """The ``GOALVLM_*`` settings of the driver: a cluster's nodes do not inherit its environment."""
    return {k: v for k, v in os.environ.items() if k.upper().startswith("GOALVLM_")}


def play_on_worker(
    index: int,
    options: dict[str, Any],
    draw: bool,
    revision: str,
    settings: dict[str, str],
    config_text: str | None,
) -> tuple[dict[str, Any], bytes | None]:
    """The Ray task: one episode, with the same one-thread setup, ``GOALVLM_*`` settings and ``--config`` file
    (sent as text: a node need not hold it) as a local worker; its record carries the environment of the node
    it ran on."""
    from goalvlm.evaluation.cli import _worker_init
    from goalvlm.evaluation.environment import current_environment, environment_id
    from goalvlm.evaluation.runner import play_episode_job

    _worker_init()
    for name in [k for k in os.environ if k.upper().startswith("GOALVLM_") and k not in settings]:
        del os.environ[name]  # a node's own settings would change the run the driver recorded
    os.environ.update(settings)
    with tempfile.TemporaryDirectory(prefix="goalvlm-eval-") as folder:
        if config_text is not None:
            config = Path(folder) / "config.yaml"
            config.write_text(config_text)
            options = {**options, "config": str(config)}  # the file is read from here only: the record names none
        record, picture = play_episode_job(index, options, draw_trajectory=draw)
    environment = current_environment()
    record.update({"git_revision": revision, "environment": environment, "environment_id": environment_id(environment)})
    return record, picture


def store_result(store: RunStore, record: dict[str, Any], picture: bytes | None) -> None:
    """The picture first, then the record: a folder that holds an episode's record holds its picture."""
    if picture is not None:
        from goalvlm.evaluation.runner import trajectory_picture_path

        # the driver names the path itself: a record from another machine only says that there is one
        rel = trajectory_picture_path(record["episode_id"])
        atomic_write_bytes(store.root / rel, picture)
        record["trajectory_picture"] = str(rel)
    store.write_episode(record["episode_id"], record)


def run_on_ray(
    ray: Any, store: RunStore, jobs: list[tuple[int, bool]], options: dict[str, Any], revision: str
) -> Iterator[dict[str, Any]]:
    """Run ``(index, draw)`` jobs as Ray tasks of one CPU each, store each record as it arrives and yield it.

    Leaving early (Ctrl-C, a failed episode) cancels the tasks still running; those finished by then are
    stored first."""
    task = ray.remote(num_cpus=1)(play_on_worker)
    settings = goalvlm_environment()
    config_text = Path(options["config"]).read_text() if options.get("config") else None
    options_ref = ray.put(options)
    pending = {task.remote(index, options_ref, draw, revision, settings, config_text): index for index, draw in jobs}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                pending.pop(ref)
                record, picture = ray.get(ref)
                store_result(store, record, picture)
                yield record
    finally:
        if pending:
            _keep_finished_cancel_the_rest(ray, store, list(pending))


def _keep_finished_cancel_the_rest(ray: Any, store: RunStore, refs: list[Any]) -> None:
    ready, running = ray.wait(refs, num_returns=len(refs), timeout=0)
    for ref in running:
        ray.cancel(ref, force=True)
    for ref in ready:
        try:
            record, picture = ray.get(ref)
        except Exception:  # a failed episode leaves nothing to keep
            continue
        store_result(store, record, picture)
