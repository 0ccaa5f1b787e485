"""Branch-free sin, cos and arcsin for numba loops that the compiler can vectorise.

Why hand written: numba (without Intel's SVML, which this build does not have) lowers
``math.sin`` / ``np.sin`` to a libm call per element, and LLVM cannot vectorise a loop
that calls libm, so every trigonometric call in the environment's kernels costs a scalar
call (~10-20 ns) and blocks SIMD for the whole loop. No library the project keeps offers
an inlinable SIMD sin/cos for numba (numpy's SIMD ufuncs work on whole arrays, not inside
a fused loop). The functions here are plain arithmetic and selects, ``inline="always"``,
so a loop that calls them compiles to AVX2 code (4 doubles a lane group).

Scheme (the classic Cody-Waite / Cephes one, coefficients derived here, see below):

- ``sincos``: q = rint(|x| 2/pi); r = |x| - q pi/2 with pi/2 split in four parts, the
  first three of 33 significant bits so that q x part is exact for q < 2^20 (no FMA
  needed, so the result does not depend on whether the CPU has one); sin and cos of r in
  [-pi/4, pi/4] from their Taylor series to r^17 / r^16 (the next terms are below 0.03 ulp
  there); the quadrant q mod 4 swaps and negates them. The sign is applied last:
  sin(-x) = -sin(x) and cos(-x) = cos(x) exactly, sin(+-0) = +-0, cos(0) = 1. Accurate to
  ~1 ulp for |x| <= ``TRIG_MAX`` (tests/test_fastmath.py measures it); beyond, the reduced
  argument loses bits: callers check ``in_trig_range`` and fall back to ``math.sin`` there
  (outside the vectorised loop). NaN and +-inf give NaN.
- ``exp``: k = rint(x / ln 2), r = x - k ln 2 (ln 2 in two parts, the first of 32 bits),
  exp(r) from its Taylor series to r^13 (|r| <= ln 2 / 2: the rest < 0.05 ulp), times 2^k
  made from its bits (two factors, so that subnormal results come out too). ~1 ulp;
  overflow gives inf, underflow 0, NaN NaN. ``one_minus_tanh(y)`` = 2 / (1 + exp(2 y)),
  the rewards' 1 - tanh(c e) (more accurate than 1 - tanh where tanh is near 1).
- ``arctan2``: the ratio min / max of |x|, |y| in [0, 1]; above tan(pi / 8),
  atan t = pi / 4 + atan((t - 1) / (t + 1)); atan u = u + u^3 Q(u^2) on |u| <= tan(pi / 8)
  with Q a degree-10 polynomial (fitted as R below; fit error 5e-17); then the octant.
  ~2 ulp; numpy's values at zeros (signed) and infinities; NaN NaN.
- ``arcsin``: |y| <= 1/2: y + y^3 R(y^2); above: pi/2 - 2 asin(sqrt((1 - |y|) / 2)) with
  the same R, a degree-12 polynomial fitted on [0, 1/4] (Chebyshev fit in 200-bit
  arithmetic with mpmath, coefficients rounded to double; fit error 2e-17). |y| > 1 or
  NaN gives NaN.

All functions are strict IEEE (no fastmath flags), so the numbers are the same on every
machine and in every loop they are inlined into.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

# pi/2 = _PIO2_1 + _PIO2_2 + _PIO2_3 + _PIO2_4 to 7e-49 (the leading 33, 33, 33 and 53
# bits of pi/2; 0x1.921fb544p+0, 0x1.0b4611a6p-34, 0x1.3198a2ep-69, 0x1.b839a252049c1p-104)
_PIO2_1 = 1.5707963267341256
_PIO2_2 = 6.077100506303966e-11
_PIO2_3 = 2.0222662487111665e-21
_PIO2_4 = 8.4784276603689e-32
_TWO_OVER_PI = 0.6366197723675814
_PIO2_HI = 1.5707963267948966  # fl(pi / 2)
_PIO2_LO = 6.123233995736766e-17  # pi / 2 - fl(pi / 2)

# q x _PIO2_1 is exact while q < 2^20 (33 + 20 bits): the range of the reduction
TRIG_MAX = 2.0**19 * math.pi

# Taylor coefficients (-1)^k / (2k + 1)! and (-1)^k / (2k)!
_S3, _S5, _S7, _S9 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0
_S11, _S13, _S15, _S17 = (
    -1.0 / 39916800.0,
    1.0 / 6227020800.0,
    -1.0 / 1307674368000.0,
    1.0 / 355687428096000.0,
)
_C4, _C6, _C8, _C10 = 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0, -1.0 / 3628800.0
_C12, _C14, _C16 = 1.0 / 479001600.0, -1.0 / 87178291200.0, 1.0 / 20922789888000.0

# ln 2 = _LN2_HI + _LN2_LO (_LN2_HI: 32 significant bits, 0x1.62e42feep-1)
_LN2_HI = 0.6931471803691238
_LN2_LO = 1.9082149292705877e-10
_INV_LN2 = 1.4426950408889634
# 1 / n!, n = 2 .. 13
_E2, _E3, _E4, _E5 = 1.0 / 2.0, 1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0
_E6, _E7, _E8, _E9 = 1.0 / 720.0, 1.0 / 5040.0, 1.0 / 40320.0, 1.0 / 362880.0
_E10, _E11, _E12, _E13 = 1.0 / 3628800.0, 1.0 / 39916800.0, 1.0 / 479001600.0, 1.0 / 6227020800.0

# (atan(u) - u) / u^3 as a polynomial in z = u^2 on [0, tan(pi / 8)^2], highest first
(_Q10, _Q9, _Q8, _Q7, _Q6, _Q5, _Q4, _Q3, _Q2, _Q1, _Q0) = (
    -0.01917688711906226,
    0.03923165829558719,
    -0.0508544973794026,
    0.0585814891280221,
    -0.06664511447381948,
    0.07692183190826087,
    -0.09090904578123903,
    0.11111111015256361,
    -0.14285714284666542,
    0.1999999999999552,
    -0.3333333333333333,
)
_TAN_PI_8 = 0.41421356237309503
_PIO4_HI = 0.7853981633974483  # fl(pi / 4)
_PIO4_LO = 3.061616997868383e-17
_PI_HI = 3.141592653589793  # fl(pi)
_PI_LO = 1.2246467991473532e-16

# (asin(s) - s) / s^3 as a polynomial in z = s^2 on [0, 1/4], highest degree first
_ASIN_R = (
    0.028757851367421566,
    -0.014851887071247204,
    0.01740087944269402,
    0.005457506718640358,
    0.01032281435018578,
    0.011479177415184906,
    0.013971212973552933,
    0.017352392720869973,
    0.02237217294214989,
    0.030381944138531247,
    0.04464285714635543,
    0.07499999999998433,
    0.16666666666666669,
)
(_R12, _R11, _R10, _R9, _R8, _R7, _R6, _R5, _R4, _R3, _R2, _R1, _R0) = _ASIN_R


@njit(cache=True, inline="always")
def in_trig_range(x):
    """Whether ``sincos(x)`` is accurate (|x| <= TRIG_MAX; False for NaN and inf, whose
    result is NaN anyway)."""
    return abs(x) <= TRIG_MAX


@njit(cache=True, inline="always")
def sincos(x):
    """(sin x, cos x), ~1 ulp for |x| <= TRIG_MAX (module docstring)."""
    ax = abs(x)
    q = np.rint(ax * _TWO_OVER_PI)
    r = ax - q * _PIO2_1
    r = r - q * _PIO2_2
    r = r - q * _PIO2_3
    r = r - q * _PIO2_4
    z = r * r
    ps = _S9 + z * (_S11 + z * (_S13 + z * (_S15 + z * _S17)))
    ps = r + r * z * (_S3 + z * (_S5 + z * (_S7 + z * ps)))
    pc = _C10 + z * (_C12 + z * (_C14 + z * _C16))
    pc = 1.0 - 0.5 * z + z * z * (_C4 + z * (_C6 + z * (_C8 + z * pc)))
    # quadrant q mod 4 in floating point (exact for q < 2^52; no int conversion of NaN)
    f = q * 0.25 - np.floor(q * 0.25)  # 0, 0.25, 0.5 or 0.75
    odd = f == 0.25 or f == 0.75
    s = pc if odd else ps
    c = ps if odd else pc
    s = -s if f >= 0.5 else s
    c = -c if (f == 0.25 or f == 0.5) else c
    # odd, sign last (a multiplication by +-1 is exact): sin(-x) = -sin(x), sin(-0) = -0
    return s * math.copysign(1.0, x), c


@njit(cache=True, inline="always")
def sin(x):
    """sin x (see sincos)."""
    return sincos(x)[0]


@njit(cache=True, inline="always")
def cos(x):
    """cos x (see sincos)."""
    return sincos(x)[1]


@njit(cache=True, inline="always")
def _asin_r(z):
    p = _R8 + z * (_R9 + z * (_R10 + z * (_R11 + z * _R12)))
    p = _R4 + z * (_R5 + z * (_R6 + z * (_R7 + z * p)))
    return _R0 + z * (_R1 + z * (_R2 + z * (_R3 + z * p)))


@njit(cache=True, inline="always")
def arcsin(y):
    """arcsin y, ~1-2 ulp on [-1, 1]; NaN outside (module docstring)."""
    ay = abs(y)
    big = ay > 0.5
    w = 0.5 * (1.0 - ay)  # exact for ay in [1/2, 1]
    z = w if big else ay * ay
    s = math.sqrt(w) if big else ay  # sqrt of a negative (|y| > 1) is NaN
    p = s + s * z * _asin_r(z)
    a = (_PIO2_HI - 2.0 * p) + _PIO2_LO if big else p
    return a * math.copysign(1.0, y)  # odd, arcsin(-0) = -0


@intrinsic
def _bits_as_float(typingctx, bits):
    """The float64 whose IEEE 754 bits are the int64 ``bits`` (an LLVM bitcast, which
    vectorises; numba has no scalar view of one type as another)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@njit(cache=True, inline="always")
def _pow2(k):
    """2.0 ** k for an integer-valued float k in [-1022, 1023]."""
    return _bits_as_float((np.int64(k) + 1023) << 52)


@njit(cache=True, inline="always")
def exp(x):
    """e^x, ~1 ulp; inf above ~709.78, 0 below ~-745.1, NaN for NaN (module docstring)."""
    xc = x if x > -746.0 else -746.0  # (NaN -> -746: k stays an integer; NaN put back last)
    xc = xc if xc < 710.0 else 710.0
    k = np.rint(xc * _INV_LN2)
    r = (xc - k * _LN2_HI) - k * _LN2_LO
    p = _E10 + r * (_E11 + r * (_E12 + r * _E13))
    p = _E6 + r * (_E7 + r * (_E8 + r * (_E9 + r * p)))
    p = 1.0 + r * (1.0 + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * p)))))
    k1 = np.floor(k * 0.5)  # 2^k = 2^k1 2^(k - k1), each factor a normal number
    e = p * _pow2(k1) * _pow2(k - k1)
    return x if x != x else e


@njit(cache=True, inline="always")
def one_minus_tanh(y):
    """1 - tanh y = 2 / (1 + e^(2 y)), ~2 ulp; NaN for NaN (module docstring)."""
    return 2.0 / (1.0 + exp(2.0 * y))


@njit(cache=True, inline="always")
def arctan2(y, x):
    """atan2(y, x) in [-pi, pi], ~2 ulp; numpy's values for signed zeros and infinities,
    NaN for NaN (module docstring)."""
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    num = ax if swap else ay
    den = ay if swap else ax
    t = num / den if den > 0.0 else 0.0  # (0, 0): 0
    t = 1.0 if (ax == ay and den > 0.0) else t  # (inf, inf): 1, not NaN
    big = t > _TAN_PI_8
    u = (t - 1.0) / (t + 1.0) if big else t
    z = u * u
    q = _Q6 + z * (_Q7 + z * (_Q8 + z * (_Q9 + z * _Q10)))
    q = _Q0 + z * (_Q1 + z * (_Q2 + z * (_Q3 + z * (_Q4 + z * (_Q5 + z * q)))))
    a = u + u * z * q
    a = _PIO4_HI + (a + _PIO4_LO) if big else a  # atan t, in [0, pi / 4]
    # the octant: c + a or c - a, with c = 0, pi / 2 or pi in two parts (c_hi + c_lo)
    neg_x = math.copysign(1.0, x) < 0.0
    c_hi = (_PIO2_HI if swap else _PI_HI) if neg_x else (_PIO2_HI if swap else 0.0)
    c_lo = (_PIO2_LO if swap else _PI_LO) if neg_x else (_PIO2_LO if swap else 0.0)
    a = -a if (swap != neg_x) else a
    a = ((c_hi + a) + c_lo) * math.copysign(1.0, y)
    return a if (x == x and y == y) else x + y
