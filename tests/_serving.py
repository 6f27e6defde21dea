"""Helpers of the model-server tests: real uvicorn servers in a thread on free 127.0.0.1 ports."""

from __future__ import annotations

import base64
import contextlib
import socket
import time

import httpx
import numpy as np
from goalvlm.perception import GroundTruth, InstanceInfo
from goalvlm.serve import import_services_module, load_service_module

BackgroundServer = import_services_module("services.common.http").BackgroundServer


def detector_app_factory():
    return load_service_module("detector").create_app


def reasoner_app_factory():
    return load_service_module("reasoner").create_app


def wait_ready(url: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url + "/ready", timeout=1.0).status_code == 200:
                return
        time.sleep(0.05)
    raise TimeoutError(f"{url} not ready after {timeout_s} s")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene(height: int = 120, width: int = 160, seed: int = 0) -> tuple[np.ndarray, GroundTruth]:
    """An RGB frame and simulator ground truth with a refrigerator, a sofa and an id above 255."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    ids = np.zeros((height, width), np.int32)
    ids[20:70, 30:80] = 5
    ids[75:110, 10:60] = 7
    ids[10:40, 100:150] = 300
    ids[90:118, 120:140] = -2  # another agent (renderer convention: agent k is -(k + 1))
    # metric depth that no millimetre grid holds exactly: the wire must not perturb the sim's seeded noise
    depth = (2.5 + 0.3 * rng.random((height, width))).astype(np.float32)
    depth[ids == 7] = 1.8123
    instances = {
        5: InstanceInfo(5, "refrigerator", "a white refrigerator", "kitchen"),
        7: InstanceInfo(7, "sofa", "a grey fabric sofa", "living room"),
        300: InstanceInfo(300, "toilet", "a white toilet", "bathroom"),
    }
    return rgb, GroundTruth(ids, instances, depth)


def b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")
