"""The shared text encoder (the local MiniLM checkpoint): unit vectors, and a cache that cannot grow without
end however many new labels requests bring."""

from __future__ import annotations

import numpy as np
from goalvlm.text import TextEncoder


def test_the_encoder_cache_keeps_the_most_recent_labels_within_its_bound():
    encoder = TextEncoder(max_cached=3)
    first = encoder.encode("refrigerator")
    assert first.shape == (384,) and abs(float(np.linalg.norm(first)) - 1.0) < 1e-5
    encoder.encode(["sofa", "lamp", "mug", "towel"])
    assert encoder.cached == ["lamp", "mug", "towel"]
    encoder.encode("lamp")  # used again: the last to go
    encoder.encode("bed")
    assert encoder.cached == ["towel", "lamp", "bed"]
    assert float(encoder.encode("refrigerator") @ first) > 0.9999  # an evicted label comes back the same
