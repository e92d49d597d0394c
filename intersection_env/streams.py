"""The random streams of N games at once: numpy's SeedSequence and PCG64 written over arrays of games.

Game i of ``VectorIntersectionEnv.reset(seed=s)`` draws its initial states from the stream of the generator
``parallel_env().reset(seed=game_seed(s, i))`` creates (:func:`game_seed`). :class:`ArrayStreams` holds the N
streams as arrays (32 bytes per game, one pass of array code per draw); it is checked against numpy's own
generators once per process (:func:`array_streams_exact`), and where the two would differ
:class:`GeneratorStreams` holds one numpy generator per game instead (:func:`game_streams` picks).
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from .game import initial_state
from .params import DEFAULT_PARAMS, GameParams

__all__ = [
    "ArrayStreams",
    "GeneratorStreams",
    "array_streams_exact",
    "check_seed",
    "game_seed",
    "game_seeds",
    "game_streams",
]


def check_seed(seed: Any) -> int | None:
    """A reset seed as an int (None stays None); anything else than None or an integer >= 0 is a ValueError."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0):
        raise ValueError(f"seed must be None or a non-negative integer; got {seed!r}")
    return None if seed is None else int(seed)


def game_seed(seed: int, index: int) -> int:
    """The PettingZoo env seed of game ``index`` of ``reset(seed=seed)``: a 64-bit integer from numpy's SeedSequence.

    ``SeedSequence(seed, spawn_key=(index,))``: independent streams for every (seed, index), and game i's
    seed does not depend on the number of games.
    """
    return int(np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(1, np.uint64)[0])


# ------------------------------------------------------------------------ the games' random streams
# numpy's SeedSequence (bit_generator.pyx) and PCG64 (pcg64.h, XSL-RR 128/64) written over arrays of games,
# so N generators cost N·32 bytes and one pass of array code instead of N Python objects.
_M32 = 0xFFFFFFFF
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT_HI, _PCG_MULT_LO = 0x2360ED051FC65DA4, 0x4385DF649FCCF645  # PCG's 128-bit default multiplier
_U32, _U64 = np.uint32, np.uint64


def _uint32_words(value: int) -> list[int]:
    """A non-negative integer as numpy's SeedSequence reads it: 32-bit words, lowest first ([0] for 0)."""
    words = [] if value else [0]
    while value:
        words.append(value & _M32)
        value >>= 32
    return words


class _Hash:
    """SeedSequence's multiplicative hash, whose constant advances at every call (one per word hashed)."""

    def __init__(self, init: int, mult: int) -> None:
        self.const, self.mult = init, mult

    def __call__(self, value: NDArray[np.uint32]) -> NDArray[np.uint32]:
        value = value ^ _U32(self.const)
        self.const = (self.const * self.mult) & _M32
        value *= _U32(self.const)
        value ^= value >> _U32(16)
        return value


def _mix(x: NDArray[np.uint32], y: NDArray[np.uint32]) -> NDArray[np.uint32]:
    out = _U32(_MIX_L) * x - _U32(_MIX_R) * y
    out ^= out >> _U32(16)
    return out


def _seed_pools(words: list[NDArray[np.uint32]]) -> list[NDArray[np.uint32]]:
    """The 4-word pools of SeedSequences whose entropy is ``words`` (each word an array over games, broadcast).

    numpy's ``mix_entropy``: the first 4 words (0 where there are fewer) hashed and mixed with each other, then
    every further word mixed into each pool word. Words the games share can be (1,) arrays: they cost nothing.
    """
    hashmix = _Hash(_INIT_A, _MULT_A)
    zero = np.zeros(1, dtype=_U32)
    pool = [hashmix(words[i] if i < len(words) else zero) for i in range(4)]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = _mix(pool[dst], hashmix(pool[src]))
    for word in words[4:]:
        for dst in range(4):
            pool[dst] = _mix(pool[dst], hashmix(word))
    return pool


def _pool_state64(pool: list[NDArray[np.uint32]], n_words: int) -> list[NDArray[np.uint64]]:
    """``SeedSequence.generate_state(n_words, np.uint64)`` of the pools: n_words arrays of uint64."""
    hashmix = _Hash(_INIT_B, _MULT_B)
    words32 = [hashmix(pool[i % 4]) for i in range(2 * n_words)]
    return [words32[2 * j].astype(_U64) | (words32[2 * j + 1].astype(_U64) << _U64(32)) for j in range(n_words)]


def game_seeds(seed: int, n: int) -> NDArray[np.uint64]:
    """(n,) uint64: :func:`game_seed` (seed, i) of i = 0..n−1 (n < 2**32), computed for all games at once."""
    run = _uint32_words(seed)
    run += [0] * (4 - len(run))  # numpy pads the run entropy to the pool size when there is a spawn key
    words = [np.array([w], dtype=_U32) for w in run] + [np.arange(n, dtype=_U32)]
    return _pool_state64(_seed_pools(words), 1)[0]


def _mulhi64(a: NDArray[np.uint64], b: int) -> NDArray[np.uint64]:
    """The high 64 bits of the 128-bit products a·b (a uint64 array, b a 64-bit constant), by 32-bit limbs."""
    a0, a1 = a & _U64(_M32), a >> _U64(32)
    b0, b1 = _U64(b & _M32), _U64(b >> 32)
    p01, p10 = a0 * b1, a1 * b0
    mid = a0 * b0
    mid >>= _U64(32)
    mid += p01 & _U64(_M32)
    mid += p10 & _U64(_M32)
    mid >>= _U64(32)
    a1 *= b1
    a1 += p01 >> _U64(32)
    a1 += p10 >> _U64(32)
    a1 += mid
    return a1


def _add128(hi: NDArray[np.uint64], lo: NDArray[np.uint64], add_hi, add_lo) -> None:
    """(hi, lo) += (add_hi, add_lo) modulo 2**128, in place."""
    lo += add_lo
    carry = lo < add_lo
    hi += add_hi
    hi += carry


def _pcg_step(s: NDArray[np.uint64]) -> None:
    """One PCG64 state step of the generators ``s`` (4, M) = (state hi, state lo, inc hi, inc lo), in place."""
    hi, lo, inc_hi, inc_lo = s
    new_hi = _mulhi64(lo, _PCG_MULT_LO)
    new_hi += lo * _U64(_PCG_MULT_HI)
    new_hi += hi * _U64(_PCG_MULT_LO)
    lo *= _U64(_PCG_MULT_LO)
    hi[...] = new_hi
    _add128(hi, lo, inc_hi, inc_lo)


def _pcg_double(s: NDArray[np.uint64]) -> NDArray[np.float64]:
    """The next double in [0, 1) of each generator ``s`` (4, M) (numpy's ``next_double`` of PCG64), stepping it."""
    _pcg_step(s)
    hi, lo = s[0], s[1]
    x = hi ^ lo
    rot = hi >> _U64(58)
    out = x >> rot
    out |= x << ((_U64(64) - rot) & _U64(63))  # XSL-RR output
    out >>= _U64(11)
    return out.astype(np.float64) * (1.0 / 9007199254740992.0)


class ArrayStreams:
    """The PCG64 generators of ``seeding.np_random(game_seed(seed, i))``, i < n, as one (4, n) uint64 array."""

    def __init__(self, seed: int, n: int) -> None:
        seeds = game_seeds(seed, n)
        words = [(seeds & _U64(_M32)).astype(_U32), (seeds >> _U64(32)).astype(_U32)]  # [lo] ≡ [lo, 0] here
        v0, v1, v2, v3 = _pool_state64(_seed_pools(words), 4)  # PCG64(SeedSequence(seed_i)) seeding words
        s = np.zeros((4, n), dtype=_U64)
        s[2] = (v2 << _U64(1)) | (v3 >> _U64(63))  # inc = (initseq << 1) | 1, initseq = v2·2^64 + v3
        s[3] = (v3 << _U64(1)) | _U64(1)
        _pcg_step(s)  # pcg_setseq_128_srandom_r: state = 0, step, state += initstate, step
        _add128(s[0], s[1], v0, v1)
        _pcg_step(s)
        self._s = s

    def initial_states(self, games: NDArray[np.int64] | None, params: GameParams) -> NDArray[np.float64]:
        """(4, M) the next initial states (d1, v1, d2, v2) of ``games`` (None: all), as ``game.initial_state`` draws."""
        s = self._s if games is None else self._s[:, games]
        low, scale = params.d0_low, params.d0_high - params.d0_low  # Generator.uniform: low + (high − low)·u
        out = np.empty((4, s.shape[1]))
        out[0] = low + scale * _pcg_double(s)
        out[2] = low + scale * _pcg_double(s)
        out[1] = out[3] = float(params.v0)
        if games is not None:
            self._s[:, games] = s
        return out


class GeneratorStreams:
    """The same streams as :class:`ArrayStreams` from one numpy generator per game (where those would differ)."""

    def __init__(self, seed: int, n: int) -> None:
        self._rngs = [seeding.np_random(game_seed(seed, i))[0] for i in range(n)]

    def initial_states(self, games: NDArray[np.int64] | None, params: GameParams) -> NDArray[np.float64]:
        """(4, M) the next initial states of ``games`` (None: all), one ``game.initial_state`` call per game."""
        games = range(len(self._rngs)) if games is None else games.tolist()
        out = np.empty((4, len(games)))
        for col, i in enumerate(games):
            out[:, col] = initial_state(self._rngs[i], params)
        return out


_ARRAY_STREAMS_EXACT: list[bool] = []


def array_streams_exact() -> bool:
    """Whether :class:`ArrayStreams` gives numpy's own draws here (checked once per process on 1,024 draws)."""
    if not _ARRAY_STREAMS_EXACT:
        same = True
        for seed in (0, 2**64 + 5):  # one- and three-word seeds; 32 games, 8 episodes
            array = ArrayStreams(seed, 32)
            ours = np.stack([array.initial_states(None, DEFAULT_PARAMS) for _ in range(8)], axis=1)  # (4, 8, 32)
            rngs = GeneratorStreams(seed, 32)._rngs  # initial_state(rng, size=8): the stream of 8 single draws
            theirs = np.stack([initial_state(rng, DEFAULT_PARAMS, size=8).T for rng in rngs], axis=-1)
            same = same and ours.tobytes() == theirs.tobytes()
        _ARRAY_STREAMS_EXACT.append(same)
    return _ARRAY_STREAMS_EXACT[0]


def game_streams(seed: int, n: int) -> ArrayStreams | GeneratorStreams:
    """Game i's generator of ``parallel_env().reset(seed=game_seed(seed, i))``, i < n, in the cheapest exact form."""
    return ArrayStreams(seed, n) if array_streams_exact() else GeneratorStreams(seed, n)
