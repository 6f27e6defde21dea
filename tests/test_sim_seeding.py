"""The vectorised seeding gives NumPy's own streams: ``np.random.default_rng(words)`` for every row."""

import numpy as np
import pytest
from goalvlm.sim.detector import _seed_words
from goalvlm.sim.seeding import StreamSeeder, seed_sequence_states


@pytest.mark.parametrize("length", [1, 2, 3, 4, 5, 6, 9])
def test_seed_sequence_states_equal_numpy_generate_state(length):
    rng = np.random.default_rng(length)
    entropy = rng.integers(0, 2**32, size=(40, length), dtype=np.uint64).astype(np.uint32)
    entropy[0] = 0  # all-zero words
    entropy[1] = 0xFFFFFFFF  # every bit set: the uint32 wrap-around paths
    want = np.stack([np.random.SeedSequence(row).generate_state(4, np.uint64) for row in entropy])
    assert np.array_equal(seed_sequence_states(entropy), want)


def test_streams_draw_what_default_rng_draws_in_the_given_order():
    # mixed lengths, as _seed_words gives when a hash happens to fit 32 bits
    entropy = [_seed_words(0, 2, 2**63 + 17, 2**62 + 5), _seed_words(7, 3, 11, 2**40),
               _seed_words(0, 2, 2**63 + 18, 2**62 + 6), _seed_words(1)]
    seeder = StreamSeeder()
    for words, stream in zip(entropy, seeder.streams(entropy), strict=True):
        reference = np.random.default_rng(words)
        assert np.array_equal(stream.normal(0.0, 0.6, size=13), reference.normal(0.0, 0.6, size=13))
        assert np.array_equal(stream.random(9), reference.random(9))
        assert np.array_equal(stream.integers(0, 1000, size=5), reference.integers(0, 1000, size=5))
        assert stream.random() == reference.random()


def test_bad_entropy_is_refused():
    with pytest.raises(ValueError, match="uint32"):
        seed_sequence_states(np.zeros((2, 4), np.int64))
    with pytest.raises(ValueError, match="uint32"):
        seed_sequence_states(np.zeros(4, np.uint32))
