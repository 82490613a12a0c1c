"""Private: numpy's PCG64 float32 draws, reproduced bit for bit inside numba kernels.

``numpy.random.Generator(PCG64)`` spends most of its time per float32 normal in the indirect
call to the bit generator; the synthetic renderer draws 1.2 million of them per 640 x 480 frame.
Here the generator runs inline (its 128-bit state as two 64-bit halves), and the float32 normal
and uniform draws follow numpy's own algorithms, so that for a numpy ``Generator`` ``g``

    standard_normal_f32(g, shape)  ==  g.standard_normal(shape, dtype=np.float32)
    random_f32(g, shape)           ==  g.random(shape, dtype=np.float32)

value for value, and ``g`` is left in the same state as numpy would leave it (the tests check
both against numpy). Anything that is not a plain ``PCG64`` generator goes through numpy, and
so does everything when numba no longer ships the ziggurat tables where this module looks.

References
----------
M. E. O'Neill, "PCG: A Family of Simple Fast Space-Efficient Statistically Good Algorithms for
Random Number Generation", HMC-CS-2014-0905 (2014): the 128-bit LCG and its XSL-RR output.
G. Marsaglia and W. W. Tsang, "The Ziggurat Method for Generating Random Variables", Journal of
Statistical Software 5(8), 2000: the normal sampler, with numpy's 256-layer float32 tables
(numpy's ``random_standard_normal_f``; numba ships the same tables).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

try:  # numba's copy of numpy's ziggurat tables (a private module: if it moves, use numpy)
    from numba.np.random._constants import (
        fi_float,
        ki_float,
        wi_float,
        ziggurat_nor_inv_r_f,
        ziggurat_nor_r_f,
    )
except ImportError:  # pragma: no cover - depends on the numba version
    _TABLES = False
    _WI = _KI = _FI = np.zeros(0, dtype=np.float32)
    _R_F = _INV_R_F = np.float32(0.0)
else:
    _TABLES = True
    _WI = np.ascontiguousarray(wi_float, dtype=np.float32)
    _KI = np.ascontiguousarray(ki_float, dtype=np.uint32)
    _FI = np.ascontiguousarray(fi_float, dtype=np.float32)
    _R_F = np.float32(ziggurat_nor_r_f)
    _INV_R_F = np.float32(ziggurat_nor_inv_r_f)

_M64 = (1 << 64) - 1
# PCG's default 128-bit multiplier, high and low halves.
_MUL_HI = np.uint64(0x2360ED051FC65DA4)
_MUL_LO = np.uint64(0x4385DF649FCCF645)
_U32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_S58 = np.uint64(58)
_S63 = np.uint64(63)
_S64 = np.uint64(64)
_S8 = np.uint64(8)
_ONE = np.uint64(1)
_F24 = np.float32(1.0 / 16777216.0)


@intrinsic
def _mulhi64(typingctx, a, b):
    """High 64 bits of the 128-bit product of two uint64 (one machine multiply)."""
    if not (a == types.uint64 and b == types.uint64):
        return None
    sig = types.uint64(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)
        prod = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        return builder.trunc(builder.lshr(prod, ir.Constant(i128, 64)), ir.IntType(64))

    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _step(hi, lo, ihi, ilo):
    """One LCG step of the 128-bit state (hi, lo) with increment (ihi, ilo); returns the new
    state and its XSL-RR 64-bit output."""
    nlo = lo * _MUL_LO
    nhi = _mulhi64(lo, _MUL_LO) + lo * _MUL_HI + hi * _MUL_LO
    lo2 = nlo + ilo
    hi2 = nhi + ihi
    if lo2 < nlo:
        hi2 += _ONE
    x = hi2 ^ lo2
    rot = hi2 >> _S58
    return hi2, lo2, (x >> rot) | (x << ((_S64 - rot) & _S63))


@njit(cache=True, nogil=True, inline="always")
def _next32(hi, lo, ihi, ilo, has, buf):
    """numpy's PCG64 ``next_uint32``: the low half of a 64-bit output, then its high half.
    Returns the new (hi, lo, has, buf) and the value."""
    if has:
        return hi, lo, False, buf, buf
    hi, lo, r = _step(hi, lo, ihi, ilo)
    return hi, lo, True, r >> _S32, r & _U32


@njit(cache=True, nogil=True)
def _fill_normal(st, out, wi, ki, fi, r_f, inv_r_f):
    """Fill the 1-D float32 ``out`` with numpy's float32 ziggurat normals; ``st`` is the state
    [hi, lo, inc_hi, inc_lo, has_uint32, uinteger], updated in place."""
    hi = st[0]
    lo = st[1]
    ihi = st[2]
    ilo = st[3]
    has = st[4] != 0
    buf = st[5]
    for i in range(out.size):
        while True:
            hi, lo, has, buf, r = _next32(hi, lo, ihi, ilo, has, buf)
            idx = np.int64(r & np.uint64(0xFF))
            rabs = (r >> np.uint64(9)) & np.uint64(0x7FFFFF)
            # x or -x by the sign bit, as a multiplication by +-1 (no unpredictable branch).
            sgn = np.float32(1 - 2 * np.int64((r >> _S8) & _ONE))
            x = np.float32(np.int64(rabs)) * wi[idx] * sgn
            if rabs < ki[idx]:
                out[i] = x
                break
            if idx == 0:
                while True:
                    hi, lo, has, buf, r1 = _next32(hi, lo, ihi, ilo, has, buf)
                    xx = -inv_r_f * np.log1p(-(np.float32(np.int64(r1 >> _S8)) * _F24))
                    hi, lo, has, buf, r2 = _next32(hi, lo, ihi, ilo, has, buf)
                    yy = -np.log1p(-(np.float32(np.int64(r2 >> _S8)) * _F24))
                    if yy + yy > xx * xx:
                        break
                out[i] = -(r_f + xx) if (rabs >> _S8) & _ONE else r_f + xx
                break
            hi, lo, has, buf, r1 = _next32(hi, lo, ihi, ilo, has, buf)
            f = (fi[idx - 1] - fi[idx]) * (np.float32(np.int64(r1 >> _S8)) * _F24) + fi[idx]
            xd = np.float64(x)
            if np.float64(f) < math.exp(-0.5 * xd * xd):
                out[i] = x
                break
    st[0] = hi
    st[1] = lo
    st[4] = 1 if has else 0
    st[5] = buf


@njit(cache=True, nogil=True)
def _fill_uniform(st, out):
    """Fill the 1-D float32 ``out`` with numpy's float32 uniforms on [0, 1)."""
    hi = st[0]
    lo = st[1]
    ihi = st[2]
    ilo = st[3]
    has = st[4] != 0
    buf = st[5]
    for i in range(out.size):
        hi, lo, has, buf, r = _next32(hi, lo, ihi, ilo, has, buf)
        out[i] = np.float32(np.int64(r >> _S8)) * _F24
    st[0] = hi
    st[1] = lo
    st[4] = 1 if has else 0
    st[5] = buf


def _is_plain_pcg64(rng: np.random.Generator) -> bool:
    return (
        _TABLES and type(rng) is np.random.Generator and type(rng.bit_generator) is np.random.PCG64
    )


def _get_state(rng: np.random.Generator) -> np.ndarray:
    s = rng.bit_generator.state
    state, inc = s["state"]["state"], s["state"]["inc"]
    return np.array(
        [state >> 64, state & _M64, inc >> 64, inc & _M64, s["has_uint32"], s["uinteger"]],
        dtype=np.uint64,
    )


def _set_state(rng: np.random.Generator, st: np.ndarray) -> None:
    v = [int(x) for x in st]
    rng.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": (v[0] << 64) | v[1], "inc": (v[2] << 64) | v[3]},
        "has_uint32": v[4],
        "uinteger": v[5],
    }


def standard_normal_f32(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """``rng.standard_normal(shape, dtype=np.float32)``, the same values and final state."""
    if not _is_plain_pcg64(rng):
        return rng.standard_normal(shape, dtype=np.float32)
    out = np.empty(shape, dtype=np.float32)
    with rng.bit_generator.lock:  # as numpy's own methods: one draw at a time per generator
        st = _get_state(rng)
        _fill_normal(st, out.reshape(-1), _WI, _KI, _FI, _R_F, _INV_R_F)
        _set_state(rng, st)
    return out


def random_f32(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """``rng.random(shape, dtype=np.float32)``, the same values and final state."""
    if not _is_plain_pcg64(rng):
        return rng.random(shape, dtype=np.float32)
    out = np.empty(shape, dtype=np.float32)
    with rng.bit_generator.lock:
        st = _get_state(rng)
        _fill_uniform(st, out.reshape(-1))
        _set_state(rng, st)
    return out
