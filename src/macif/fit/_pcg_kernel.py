"""Compiled (numba) draws of :class:`macif.fit.hyper_rlts.SpawnedSeed`'s generator: the integers
``Generator(PCG64(SeedSequence(entropy, spawn_key))).integers(0, n, size)`` gives, bit for bit.

A stem fit draws the random triples of every section from a new generator (one per section, so a
section's circle does not depend on the others); building one in numpy (``SeedSequence``,
``PCG64``, ``Generator``) and drawing costs ~17 us, more than the Python side of the fit around
it. Here it is one call: numpy's SeedSequence hash (``numpy/random/bit_generator.pyx``), the
PCG64 seeding and XSL-RR output on 128-bit states held as two uint64 words, and Lemire's bounded
integers on the 32-bit draws (each 64-bit output gives two: the low word first), as numpy's
``random_bounded_uint64_fill`` does for ranges below 2**32. ``tests/test_fit.py`` checks it
against numpy on thousands of seeds.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._jit import JIT

# numpy.random.SeedSequence's hash constants
_INIT_A = np.uint32(0x43B0D7E5)
_MULT_A = np.uint32(0x931E8875)
_INIT_B = np.uint32(0x8B51F9DD)
_MULT_B = np.uint32(0x58F38DED)
_MIX_MULT_L = np.uint32(0xCA01F9DD)
_MIX_MULT_R = np.uint32(0x4973F715)
_SHIFT = np.uint32(16)
_POOL_SIZE = 4
# PCG64's multiplier (high, low words)
_MULT_HI = np.uint64(2549297995355413924)
_MULT_LO = np.uint64(4865540595714422341)
_LOW32 = np.uint64(0xFFFFFFFF)
_U32 = np.uint64(32)


@njit(**JIT)
def _hashmix(value, hash_const):  # pragma: no cover - compiled
    value = np.uint32(value ^ hash_const[0])
    hash_const[0] = np.uint32(hash_const[0] * _MULT_A)
    value = np.uint32(value * hash_const[0])
    return np.uint32(value ^ (value >> _SHIFT))


@njit(**JIT)
def _mix(x, y):  # pragma: no cover - compiled
    result = np.uint32(_MIX_MULT_L * x - _MIX_MULT_R * y)
    return np.uint32(result ^ (result >> _SHIFT))


@njit(**JIT)
def _seed_words(entropy):  # pragma: no cover - compiled
    """SeedSequence's pool of the assembled entropy words, then ``generate_state(4, uint64)``."""
    pool = np.zeros(_POOL_SIZE, dtype=np.uint32)
    hash_const = np.empty(1, dtype=np.uint32)
    hash_const[0] = _INIT_A
    for i in range(_POOL_SIZE):
        pool[i] = _hashmix(entropy[i] if i < len(entropy) else np.uint32(0), hash_const)
    for i_src in range(_POOL_SIZE):
        for i_dst in range(_POOL_SIZE):
            if i_src != i_dst:
                pool[i_dst] = _mix(pool[i_dst], _hashmix(pool[i_src], hash_const))
    for i_src in range(_POOL_SIZE, len(entropy)):
        for i_dst in range(_POOL_SIZE):
            pool[i_dst] = _mix(pool[i_dst], _hashmix(entropy[i_src], hash_const))
    words = np.zeros(4, dtype=np.uint64)
    h = _INIT_B
    for i in range(8):  # 32-bit words, two per uint64, low word first
        v = np.uint32(pool[i % _POOL_SIZE] ^ h)
        h = np.uint32(h * _MULT_B)
        v = np.uint32(v * h)
        words[i // 2] |= np.uint64(np.uint32(v ^ (v >> _SHIFT))) << np.uint64(32 * (i % 2))
    return words


@njit(**JIT)
def _step(s_hi, s_lo, inc_hi, inc_lo):  # pragma: no cover - compiled
    """PCG64's step ``state * MULT + inc`` (mod 2**128) on (high, low) words."""
    a_lo, a_hi = s_lo & _LOW32, s_lo >> _U32
    b_lo, b_hi = _MULT_LO & _LOW32, _MULT_LO >> _U32
    lh, hl = a_lo * b_hi, a_hi * b_lo
    ll = a_lo * b_lo
    mid = (ll >> _U32) + (lh & _LOW32) + (hl & _LOW32)
    lo = (ll & _LOW32) | (mid << _U32)
    hi = a_hi * b_hi + (lh >> _U32) + (hl >> _U32) + (mid >> _U32)  # s_lo * MULT_LO, 128 bits
    hi += s_lo * _MULT_HI + s_hi * _MULT_LO
    new_lo = lo + inc_lo
    return hi + inc_hi + np.uint64(new_lo < lo), new_lo


@njit(**JIT)
def seeded_integers(entropy, n, size):  # pragma: no cover - compiled
    """``size`` integers in ``[0, n)`` (int64, ``1 <= n < 2**32``) of the generator whose
    SeedSequence assembled the uint32 words ``entropy``."""
    w = _seed_words(entropy)
    inc_hi = (w[2] << np.uint64(1)) | (w[3] >> np.uint64(63))
    inc_lo = (w[3] << np.uint64(1)) | np.uint64(1)
    s_hi, s_lo = _step(np.uint64(0), np.uint64(0), inc_hi, inc_lo)
    lo = s_lo + w[1]
    s_hi, s_lo = _step(s_hi + w[0] + np.uint64(lo < s_lo), lo, inc_hi, inc_lo)
    out = np.empty(size, dtype=np.int64)
    n_u = np.uint64(n)
    threshold = (_LOW32 - np.uint64(n - 1)) % n_u
    spare = np.uint64(0)
    has_spare = False
    for i in range(size):
        while True:  # Lemire: reject the few low words below the threshold
            if has_spare:
                u = spare
            else:
                s_hi, s_lo = _step(s_hi, s_lo, inc_hi, inc_lo)
                value = s_hi ^ s_lo  # XSL-RR output
                rot = s_hi >> np.uint64(58)
                value = (value >> rot) | (value << ((np.uint64(64) - rot) & np.uint64(63)))
                spare = value >> _U32
                u = value & _LOW32
            has_spare = not has_spare
            m = u * n_u
            if (m & _LOW32) >= threshold:
                break
        out[i] = np.int64(m >> _U32)
    return out
