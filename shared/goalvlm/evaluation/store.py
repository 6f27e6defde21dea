"""A run folder: one JSON file per finished episode, written atomically, so a run can be resumed and an
interruption loses at most the episodes in flight."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

EPISODES_DIR = "episodes"
RUN_CONFIG = "run_config.json"
# what a run writes into its folder (goalvlm eval, and the distributed mission's extra logs and step files):
# --overwrite removes these and nothing else the folder may hold
RUN_ARTEFACTS = (RUN_CONFIG, EPISODES_DIR, "results.json", "subtasks.csv", "report.md", "figures", "trajectories",
                 "logs", "steps", "bus_drops.json")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# results are for sharing: the permissions any new file of the user gets (mkstemp alone would give 0600)
FILE_MODE = 0o666 & ~_umask()


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=_json_default))


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class RunStore:
    def __init__(self, out: str | Path) -> None:
        self.root = Path(out)
        self.episodes_dir = self.root / EPISODES_DIR

    def episode_path(self, episode_id: str) -> Path:
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in episode_id)
        return self.episodes_dir / f"{safe}.json"

    def is_done(self, episode_id: str) -> bool:
        path = self.episode_path(episode_id)
        if not path.exists():
            return False
        try:
            json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return False  # a torn or corrupt file (should not happen with atomic writes): redo it
        return True

    def write_episode(self, episode_id: str, record: dict[str, Any]) -> None:
        atomic_write_json(self.episode_path(episode_id), record)

    def load_episodes(self) -> list[dict[str, Any]]:
        records = []
        if not self.episodes_dir.exists():
            return records
        for path in sorted(self.episodes_dir.glob("*.json")):
            try:
                records.append(json.loads(path.read_text()))
            except (OSError, json.JSONDecodeError):
                continue
        return records

    def has_episodes(self) -> bool:
        return self.episodes_dir.is_dir() and any(self.episodes_dir.glob("*.json"))

    def recorded_config(self) -> dict[str, Any] | None:
        """The configuration the folder's run was started with; None when it holds none (or an unreadable one)."""
        try:
            recorded = json.loads((self.root / RUN_CONFIG).read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return recorded if isinstance(recorded, dict) else None

    @staticmethod
    def same_config(recorded: dict[str, Any], config: dict[str, Any]) -> bool:
        return recorded == json.loads(json.dumps(config, default=_json_default))

    def check_config(self, config: dict[str, Any]) -> None:
        """Refuse to mix results of different configurations in one run folder."""
        path = self.root / RUN_CONFIG
        if path.exists():
            old = json.loads(path.read_text())
            if old != json.loads(json.dumps(config, default=_json_default)):
                diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
                raise ValueError(
                    f"{self.root} holds a run with another configuration (differs in: {', '.join(diff)}); "
                    "use another --out or delete it"
                )
        else:
            atomic_write_json(path, config)
