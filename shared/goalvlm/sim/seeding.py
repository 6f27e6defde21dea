"""Many ``np.random.default_rng(words)`` streams at once: NumPy's ``SeedSequence`` and ``PCG64`` seeding
vectorised over the rows of an entropy matrix.

The simulated detector draws one independent stream per (frame, prompt): some 130 seedings per step of a
2-agent team. ``np.random.default_rng`` costs ~50-70 us each, mostly in ``SeedSequence`` and the
``PCG64`` constructor, and was ~6 % of an evaluation run. Here the SeedSequence hash runs in numpy over all
rows together and each stream is one ``PCG64.state`` assignment on a reused generator. The streams are the
very same as ``np.random.default_rng(row)`` (``tests/test_sim_seeding.py`` checks it against NumPy); NumPy
documents both algorithms as stable (NEP 19), which is what makes seeded results reproducible at all.

The constants and the order of operations are those of NumPy's ``bit_generator.pyx`` (SeedSequence, after
M. O'Neill's ``seed_seq``) and of ``pcg64.h`` (``pcg_setseq_128_srandom_r``).
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import lru_cache

import numpy as np

_POOL_SIZE = 4
_INIT_A = 0x43B0D7E5
_MULT_A = 0x931E8875
_INIT_B = 0x8B51F9DD
_MULT_B = 0x58F38DED
_MIX_MULT_L = np.uint32(0xCA01F9DD)
_MIX_MULT_R = np.uint32(0x4973F715)
_XSHIFT = np.uint32(16)
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_MASK128 = (1 << 128) - 1


@lru_cache(maxsize=64)
def _hash_constants(init: int, mult: int, n: int) -> np.ndarray:
    """The first ``n + 1`` values of a SeedSequence hash constant (it never depends on the data)."""
    out = [init]
    for _ in range(n):
        out.append((out[-1] * mult) & 0xFFFFFFFF)
    return np.array(out, dtype=np.uint32)


def _hashmix(value: np.ndarray, xor: np.ndarray, mult: np.ndarray) -> np.ndarray:
    # hashmix(value, &h): value ^= h; h *= MULT_A; value *= h; value ^= value >> 16
    value = (value ^ xor) * mult
    return value ^ (value >> _XSHIFT)


def _mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    result = _MIX_MULT_L * x - _MIX_MULT_R * y
    return result ^ (result >> _XSHIFT)


def seed_sequence_states(entropy: np.ndarray, n_words64: int = 4) -> np.ndarray:
    """``SeedSequence(row).generate_state(n_words64, np.uint64)`` of every row of a ``(K, L)`` uint32
    entropy matrix, as ``(K, n_words64)`` uint64. Rows shorter than the pool are zero-padded, as NumPy does.

    Vectorised over the rows and over the four pool words: SeedSequence's loops update the pool in place,
    but within one source word the destinations are independent, so each step is one array operation."""
    entropy = np.asarray(entropy)
    if entropy.ndim != 2 or entropy.dtype != np.uint32:
        raise ValueError(f"entropy must be a (K, L) uint32 matrix, got {entropy.dtype} {entropy.shape}")
    k, length = entropy.shape
    if length < _POOL_SIZE:
        entropy = np.concatenate([entropy, np.zeros((k, _POOL_SIZE - length), np.uint32)], axis=1)
        length = _POOL_SIZE
    calls = _POOL_SIZE * _POOL_SIZE + _POOL_SIZE * (length - _POOL_SIZE)  # hashmix calls in mix_entropy
    hc = _hash_constants(_INIT_A, _MULT_A, calls)
    with np.errstate(over="ignore"):  # uint32 wrap-around is the algorithm
        pool = _hashmix(entropy[:, :_POOL_SIZE], hc[0:4], hc[1:5])
        at = _POOL_SIZE
        for src in range(_POOL_SIZE):
            dst = [d for d in range(_POOL_SIZE) if d != src]
            mixed = _hashmix(pool[:, src:src + 1], hc[at:at + 3], hc[at + 1:at + 4])
            pool[:, dst] = _mix(pool[:, dst], mixed)
            at += 3
        for src in range(_POOL_SIZE, length):
            pool = _mix(pool, _hashmix(entropy[:, src:src + 1], hc[at:at + 4], hc[at + 1:at + 5]))
            at += 4
        hb = _hash_constants(_INIT_B, _MULT_B, 2 * n_words64)
        cycle = pool[:, np.arange(2 * n_words64) % _POOL_SIZE]
        words = _hashmix(cycle, hb[:-1], hb[1:])
    # little-endian pairs of 32-bit words, as generate_state's view(np.uint64)
    return words[:, 0::2].astype(np.uint64) | (words[:, 1::2].astype(np.uint64) << np.uint64(32))


def _pcg64_state(words: list[int]) -> tuple[int, int]:
    init_state = (words[0] << 64) | words[1]
    init_inc = (words[2] << 64) | words[3]
    inc = ((init_inc << 1) | 1) & _MASK128
    state = (inc + init_state) & _MASK128  # the first step from state 0 leaves just inc
    state = (state * _PCG_MULT + inc) & _MASK128
    return state, inc


class StreamSeeder:
    """Hands out a generator reset to ``np.random.default_rng(row)`` for each row of an entropy matrix.

    It is one generator, reused: finish drawing from a stream before asking for the next. Not thread-safe:
    the detector makes one per call."""

    def __init__(self) -> None:
        self._bit_generator = np.random.PCG64(0)
        self._generator = np.random.Generator(self._bit_generator)

    def streams(self, entropy: list[np.ndarray]) -> Iterator[np.random.Generator]:
        """One stream per entropy array (uint32 words, as ``np.random.default_rng`` takes them), in order."""
        states: list[list[int] | None] = [None] * len(entropy)
        by_length: dict[int, list[int]] = {}
        for i, words in enumerate(entropy):
            by_length.setdefault(len(words), []).append(i)
        for rows in by_length.values():
            block = np.stack([np.asarray(entropy[i], dtype=np.uint32) for i in rows])
            for i, words in zip(rows, seed_sequence_states(block).tolist(), strict=True):
                states[i] = words
        for words in states:
            state, inc = _pcg64_state(words)
            self._bit_generator.state = {"bit_generator": "PCG64", "state": {"state": state, "inc": inc},
                                         "has_uint32": 0, "uinteger": 0}
            yield self._generator


__all__ = ["StreamSeeder", "seed_sequence_states"]
