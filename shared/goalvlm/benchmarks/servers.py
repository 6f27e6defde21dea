"""Model servers over HTTP: requests per second and p50/p99 latency with 4 concurrent clients.

Each benchmark starts the real server (uvicorn, in a thread of this process, on a free 127.0.0.1 port)
and drives it with 4 client threads through the library clients, so the numbers include JSON, base64,
PNG and RLE coding on both sides and the clients' own cost (all on the one pinned core).

* ``detect_sim``: the ``sim`` backend, a 160 x 120 frame with 3 instances, 4 prompts per request;
* ``reason_prior``: the ``prior`` backend, 4 frontiers with landmarks, no image.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from goalvlm.perception import FrontierQuery, GroundTruth, InstanceInfo, ReasonRequest

CLIENTS = 4
REQUESTS_PER_CLIENT = 40
WARMUP_REQUESTS = 5


def _services():
    from goalvlm.serve import import_services_module, load_service_module

    return import_services_module("services.common.http"), load_service_module


def _drive(call: Callable[[], object], name: str) -> dict[str, float]:
    for _ in range(WARMUP_REQUESTS):
        call()
    latencies: list[list[float]] = [[] for _ in range(CLIENTS)]
    errors: list[BaseException] = []

    def client(i: int) -> None:
        try:
            for _ in range(REQUESTS_PER_CLIENT):
                t0 = time.perf_counter()
                call()
                latencies[i].append(time.perf_counter() - t0)
        except BaseException as exc:  # surfaced below, never swallowed
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    all_ms = np.concatenate([np.asarray(lat) for lat in latencies]) * 1e3
    return {
        f"{name}_rps": round(all_ms.size / wall, 2),
        f"{name}_p50_ms": round(float(np.percentile(all_ms, 50)), 3),
        f"{name}_p99_ms": round(float(np.percentile(all_ms, 99)), 3),
    }


def _scene() -> tuple[np.ndarray, GroundTruth]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    ids = np.zeros((120, 160), np.int32)
    ids[20:70, 30:80] = 5
    ids[75:110, 10:60] = 7
    ids[10:40, 100:150] = 9
    depth = np.full((120, 160), 2.5, np.float32)
    instances = {5: InstanceInfo(5, "refrigerator"), 7: InstanceInfo(7, "sofa"), 9: InstanceInfo(9, "toilet")}
    return rgb, GroundTruth(ids, instances, depth)


def bench_detect_sim() -> dict[str, float]:
    from goalvlm.backends import make_detector
    from goalvlm.clients import DetectorClient
    from goalvlm.config import DetectorConfig, GoalVLMConfig

    http, load = _services()
    app = load("detector").create_app(GoalVLMConfig(), detector=make_detector(DetectorConfig(backend="sim")))
    rgb, gt = _scene()
    prompts = ["refrigerator", "sofa", "bed", "sink"]
    with http.BackgroundServer(app) as url, DetectorClient(url, timeout_s=30) as client:
        return _drive(lambda: client.detect(rgb, prompts, 0.3, gt), "detect_sim")


def bench_reason_prior() -> dict[str, float]:
    from goalvlm.backends import make_reasoner
    from goalvlm.clients import ReasonerClient
    from goalvlm.config import GoalVLMConfig, ReasonerConfig

    http, load = _services()
    app = load("reasoner").create_app(GoalVLMConfig(), reasoner=make_reasoner(ReasonerConfig(backend="prior")))
    request = ReasonRequest(
        goal="refrigerator",
        frontiers=[FrontierQuery(0, 2.0, 0.4, ["stove", "sink"]), FrontierQuery(1, 3.5, -1.0, ["bed"]),
                   FrontierQuery(2, 1.2, 2.5, []), FrontierQuery(3, 5.0, 0.0, ["sofa", "tv"])],
        visible_labels=["table", "chair"],
        history=["entered the hallway"],
    )
    with http.BackgroundServer(app) as url, ReasonerClient(url, timeout_s=30) as client:
        return _drive(lambda: client.reason(request), "reason_prior")


BENCHMARKS = {
    "detect_sim_rps": bench_detect_sim,
    "reason_prior_rps": bench_reason_prior,
}
