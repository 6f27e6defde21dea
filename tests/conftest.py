"""Shared fixtures. Tests are seeded and fast; integration tests start real processes on 127.0.0.1."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
TUM_DIR = SHARED_DATA / "tum-fr1-xyz"


@pytest.fixture
def tum_dir() -> Path:
    if not (TUM_DIR / "associations.txt").exists():
        pytest.skip(f"TUM RGB-D sample not found at {TUM_DIR} (read-only data beside the project)")
    return TUM_DIR
