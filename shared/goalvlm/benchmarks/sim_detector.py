"""The simulated detector on a processed frame (160 x 120) with the goal and the default landmark prompts."""

from __future__ import annotations

import numpy as np

from goalvlm.benchmarks import prefixed, time_ms
from goalvlm.config import PolicyConfig


def _frame(seed: int = 0, height: int = 120, width: int = 160):
    from goalvlm.perception import GroundTruth, InstanceInfo

    rng = np.random.default_rng(seed)
    categories = ["refrigerator", "mug", "sofa", "armchair", "bed", "tv", "mirror", "book", "sink", "lamp"]
    ids = np.zeros((height, width), np.int32)
    depth = np.full((height, width), 4.0, np.float32)
    instances = {}
    for iid, category in enumerate(categories, start=1):
        h, w = int(rng.integers(5, 50)), int(rng.integers(5, 60))
        y, x = int(rng.integers(0, height - h)), int(rng.integers(0, width - w))
        ids[y:y + h, x:x + w] = iid
        depth[y:y + h, x:x + w] = rng.uniform(1.0, 5.0)
        instances[iid] = InstanceInfo(iid, category, f"the {category} in the room")
    return GroundTruth(ids, instances, depth)


def bench_sim_detector() -> dict[str, float]:
    from goalvlm.sim.detector import SimDetector

    detector = SimDetector(seed=0)
    prompts = ["the blue armchair by the window", *PolicyConfig().landmark_vocabulary]
    frames = [_frame(s) for s in range(8)]
    counter = iter(range(10**9))

    def run() -> None:
        detector.detect(None, prompts, 0.3, frames[next(counter) % len(frames)])

    return prefixed(f"sim_detect_160x120_{len(prompts)}prompts", time_ms(run, repeats=100, warmup=10))


BENCHMARKS = {"sim_detector": bench_sim_detector}
