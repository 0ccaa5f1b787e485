"""aircap.task.fastmath: the vectorisable sin / cos / arcsin against numpy, in ulp."""

import math
import re

import numpy as np
import pytest
from numba import njit

from aircap.task import fastmath as fm


@njit(cache=True)
def _sincos_loop(x, s, c):
    for i in range(x.shape[0]):
        s[i], c[i] = fm.sincos(x[i])


@njit(cache=True)
def _arcsin_loop(y, out):
    for i in range(y.shape[0]):
        out[i] = fm.arcsin(y[i])


@njit(cache=True)
def _scalar(x):
    return fm.sin(x), fm.cos(x), fm.arcsin(x), fm.in_trig_range(x)


def _sincos(x):
    x = np.ascontiguousarray(x, dtype=np.float64)
    s, c = np.empty_like(x), np.empty_like(x)
    _sincos_loop(x, s, c)
    return s, c


def _arcsin(y):
    y = np.ascontiguousarray(y, dtype=np.float64)
    out = np.empty_like(y)
    _arcsin_loop(y, out)
    return out


def _ulps(a, ref):
    """|a - ref| in units of ref's last place (the smallest subnormal at 0)."""
    return np.abs(a - ref) / np.maximum(np.spacing(np.abs(ref)), 5e-324)


def _trig_points():
    rng = np.random.default_rng(0)
    return np.concatenate(
        [
            np.linspace(-4 * np.pi, 4 * np.pi, 200_001),  # dense over the simulator's range
            rng.uniform(-1e3, 1e3, 50_000),
            rng.uniform(-fm.TRIG_MAX, fm.TRIG_MAX, 50_000),  # large arguments
            np.arange(-2000, 2001) * (np.pi / 2),  # next to multiples of pi/2 (cancellation)
            np.geomspace(1e-300, 1.0, 2000),  # tiny: sin x = x
        ]
    )


def test_sincos_error_in_ulp():
    x = _trig_points()
    s, c = _sincos(x)
    # numpy's own error is <= 1 ulp: 2 ulp of numpy is <= ~1.5 ulp of the exact value
    assert _ulps(s, np.sin(x)).max() <= 2.0
    assert _ulps(c, np.cos(x)).max() <= 2.0
    small = np.abs(x) <= 4 * np.pi
    assert _ulps(s[small], np.sin(x[small])).max() <= 1.0
    assert _ulps(c[small], np.cos(x[small])).max() <= 1.0
    # most results are numpy's to the bit
    assert (s == np.sin(x)).mean() > 0.7 and (c == np.cos(x)).mean() > 0.7


def test_sincos_exact_values_and_symmetry():
    x = np.array([0.0, -0.0])
    s, c = _sincos(x)
    assert s[0] == 0.0 and not np.signbit(s[0]) and s[1] == 0.0 and np.signbit(s[1])
    np.testing.assert_array_equal(c, 1.0)
    x = np.random.default_rng(1).uniform(0, 100, 10_000)
    s, c = _sincos(x)
    sn, cn = _sincos(-x)
    np.testing.assert_array_equal(sn, -s)  # odd, bit for bit
    np.testing.assert_array_equal(cn, c)  # even, bit for bit
    assert (np.abs(s) <= 1.0).all() and (np.abs(c) <= 1.0).all()
    tiny = np.array([1e-300, 1e-20, 2e-9])
    np.testing.assert_array_equal(_sincos(tiny)[0], tiny)  # sin x = x to the bit
    np.testing.assert_array_equal(_sincos(tiny)[1], 1.0)


def test_non_finite_gives_nan():
    x = np.array([np.nan, np.inf, -np.inf])
    s, c = _sincos(x)
    assert np.isnan(s).all() and np.isnan(c).all()
    assert np.isnan(_arcsin(np.array([np.nan, np.inf, -np.inf, 1.0 + 1e-15, -1.5]))).all()
    assert not _scalar(np.nan)[3]
    assert not _scalar(np.inf)[3] and _scalar(fm.TRIG_MAX)[3]
    assert not _scalar(np.nextafter(fm.TRIG_MAX, np.inf))[3]


def test_scalar_functions_equal_the_loop():
    x = np.random.default_rng(2).uniform(-1, 1, 50)
    s, c = _sincos(x)
    a = _arcsin(x)
    for i, v in enumerate(x):
        si, ci, ai, _ = _scalar(v)
        assert (si, ci, ai) == (s[i], c[i], a[i])


def test_arcsin_error_in_ulp():
    rng = np.random.default_rng(3)
    y = np.concatenate(
        [
            np.linspace(-1, 1, 200_001),
            rng.uniform(-1, 1, 50_000),
            np.geomspace(1e-300, 1e-3, 1000),
            [0.5, -0.5, 1.0, -1.0, 0.8],
        ]
    )
    a = _arcsin(y)
    assert _ulps(a, np.arcsin(y)).max() <= 2.0
    assert (a == np.arcsin(y)).mean() > 0.7
    np.testing.assert_array_equal(_arcsin(-y), -a)  # odd, bit for bit
    z = _arcsin(np.array([0.0, -0.0, 1.0, -1.0]))
    assert z[0] == 0.0 and not np.signbit(z[0]) and np.signbit(z[1])
    assert z[2] == math.pi / 2 and z[3] == -math.pi / 2


# numba calls libm through a loaded address (movabsq $sin, %reg; callq *%reg); a direct call
# would name it (callq sin)
_LIBM_CALL = re.compile(r"(?:\$|\bcall[lq]?\s+)(sin|cos|tan|asin|acos|atan|atan2|sincos|exp|expm1|"
                        r"log|log1p|tanh|pow)f?\b")
# packed-double arithmetic (SSE2 mulpd, AVX vmulpd, FMA vfmadd231pd...) and its operands
_PACKED_DOUBLE = re.compile(r"^\s*v?(?:mul|add|sub|div|min|max|fn?m(?:add|sub)\d*)pd\s+(.*)$", re.M)
_REG_BITS = {"xmm": 128, "ymm": 256, "zmm": 512}


def _simd_report() -> dict:
    """For each loop over sincos / arcsin / exp / one_minus_tanh / arctan2: the widest vector
    register (bits) its packed-double arithmetic uses (0: none, a scalar loop) and the libm
    functions it still calls. Compiled for numba's target (the host, or NUMBA_CPU_NAME /
    NUMBA_CPU_FEATURES), never run, so the target need not be this CPU."""
    from numba import typeof

    arr = typeof(np.zeros(8))
    out = {}
    for fn, n_args in ((_sincos_loop, 3), (_arcsin_loop, 2), (_exp_loop, 3), (_atan2_loop, 3)):
        fresh = njit(fn.py_func, error_model="numpy")  # (no assembly for cached code)
        fresh.compile((arr,) * n_args)
        asm = fresh.inspect_asm(fresh.signatures[0])
        regs = {r for ops in _PACKED_DOUBLE.findall(asm) for r in re.findall(r"%([xyz]mm)\d+", ops)}
        out[fn.__name__] = {"vector_bits": max((_REG_BITS[r] for r in regs), default=0),
                            "libm_calls": sorted(set(_LIBM_CALL.findall(asm)))}
    return out


def _target_min_vector_bits() -> int:
    """The vector width numba's x86-64 target offers for doubles: 256 with AVX (ymm; an
    AVX-512 CPU uses zmm or, where LLVM prefers 256-bit vectors, ymm), 128 with SSE4.1
    (xmm; baseline SSE2 lacks the blends the branch-free arctan2 needs), 0 if unknown."""
    from numba.core import config

    feats = config.CPU_FEATURES
    if feats is None:
        import llvmlite.binding as ll

        feats = ll.get_host_cpu_features().flatten()
    feats = feats.split(",")
    if "+avx" in feats and config.ENABLE_AVX:
        return 256
    return 128 if "+sse4.1" in feats else 0


def _assert_vectorised(report: dict, min_bits: int) -> None:
    for name, r in report.items():
        assert not r["libm_calls"], f"{name} still calls libm: {r['libm_calls']}"
        assert r["vector_bits"] >= min_bits, (
            f"{name}: packed doubles at {r['vector_bits']} bits, the target offers {min_bits}")


def test_loops_compile_to_simd():
    """The point of the module: a loop over sincos / arcsin / exp / arctan2 has no libm call
    left and is vectorised at the width the target offers (xmm, ymm or zmm packed doubles:
    which register LLVM picks depends on the CPU, AVX2 or AVX-512, and is not the test's)."""
    min_bits = _target_min_vector_bits()
    if not min_bits:
        pytest.skip("not an x86-64 target with SSE4.1 or AVX (or its features come from "
                    "NUMBA_CPU_NAME alone): the targets are tested below")
    _assert_vectorised(_simd_report(), min_bits)


# Two x86-64 targets chosen through numba's NUMBA_CPU_NAME, with NUMBA_CPU_FEATURES empty (the
# CPU's own features, not this host's): AVX-512 (Zen 4: LLVM uses %zmm, which the old
# "vmulpd ... %ymm" check missed) and AVX2 (Zen 3: %ymm).
@pytest.mark.parametrize("cpu, avx512", [("znver4", True), ("znver3", False)])
def test_loops_vectorise_on_avx512_and_avx2_targets(cpu, avx512, tmp_path):
    """The check above on a given target CPU, in a subprocess (numba reads the target at
    import), whatever CPU runs the suite: nothing is executed, only compiled."""
    import json
    import os
    import platform
    import subprocess
    import sys
    from pathlib import Path

    import llvmlite.binding as ll

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("x86-64 targets")
    if cpu == "znver4" and ll.llvm_version_info < (16,):
        pytest.skip("znver4 is in LLVM 16 and later")
    env = {**os.environ, "NUMBA_CPU_NAME": cpu, "NUMBA_CPU_FEATURES": "",
           "NUMBA_CACHE_DIR": str(tmp_path / "numba_cache")}
    env.pop("NUMBA_ENABLE_AVX", None)
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import test_fastmath as t; "
            "print(json.dumps(t._simd_report()))")
    proc = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent)], env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "not a recognized processor" not in proc.stderr, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    _assert_vectorised(report, 256)
    widest = max(r["vector_bits"] for r in report.values())
    # ... and the target was the one asked for, not the host: 512-bit registers on Zen 4
    # (LLVM's znver4 tuning does not prefer 256-bit vectors), none on Zen 3 (no AVX-512)
    assert widest == (512 if avx512 else 256), report


@njit(cache=True, error_model="numpy")
def _exp_loop(x, e, t):
    for i in range(x.shape[0]):
        e[i] = fm.exp(x[i])
        t[i] = fm.one_minus_tanh(x[i])


def _exp(x):
    x = np.ascontiguousarray(x, dtype=np.float64)
    e, t = np.empty_like(x), np.empty_like(x)
    _exp_loop(x, e, t)
    return e, t


def test_exp_and_one_minus_tanh():
    rng = np.random.default_rng(4)
    x = np.concatenate(
        [
            np.linspace(-745.0, 709.7, 300_001),
            rng.uniform(-20, 20, 50_000),
            np.geomspace(1e-300, 1.0, 1000),
        ]
    )
    x = np.concatenate([x, -x[np.abs(x) < 709]])
    e, t = _exp(x)
    assert _ulps(e, np.exp(x)).max() <= 1.0  # subnormal results included (x < -708.4)
    assert (e == np.exp(x)).mean() > 0.8
    with np.errstate(over="ignore"):
        ref = 2.0 / (1.0 + np.exp(2.0 * x))
    # ~2 ulp each from the exact value (2 / (1 + e) rounds twice after exp), so <= 4 apart
    assert _ulps(t, ref).max() <= 4.0
    # against 1 - tanh: equal to its rounding (whose cancellation loses bits near 0)
    np.testing.assert_allclose(t, 1.0 - np.tanh(x), rtol=1e-12, atol=2e-16)
    s = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 709.79, -745.2, 1.0])
    e, t = _exp(s)
    np.testing.assert_array_equal(e[:4], [1.0, 1.0, np.inf, 0.0])
    assert np.isnan(e[4]) and e[5] == np.inf and e[6] == 0.0 and _ulps(e[7], np.e) <= 1.0
    np.testing.assert_array_equal(t[[0, 1, 2, 3]], [1.0, 1.0, 0.0, 2.0])
    assert np.isnan(t[4])


@njit(cache=True, error_model="numpy")
def _atan2_loop(y, x, out):
    for i in range(x.shape[0]):
        out[i] = fm.arctan2(y[i], x[i])


def _atan2(y, x):
    y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    y, x = np.ascontiguousarray(y.ravel()), np.ascontiguousarray(x.ravel())
    out = np.empty_like(x)
    _atan2_loop(y, x, out)
    return out


def test_arctan2_error_and_special_values():
    rng = np.random.default_rng(5)
    ang = np.linspace(-np.pi, np.pi, 100_001)
    y = np.concatenate([rng.normal(0, 10, 100_000), np.sin(ang), rng.uniform(-1e-3, 1e-3, 1000)])
    x = np.concatenate([rng.normal(0, 10, 100_000), np.cos(ang), rng.uniform(-1e3, 1e3, 1000)])
    a = _atan2(y, x)
    ref = np.arctan2(y, x)
    assert _ulps(a, ref).max() <= 3.0  # numpy's is itself ~1 ulp
    assert (a == ref).mean() > 0.6
    np.testing.assert_array_equal(_atan2(-y, x), -a)  # odd in y, bit for bit
    assert (np.abs(a) <= np.pi).all()
    # zeros (signed), infinities: numpy's values bit for bit; NaN: NaN
    sp = np.array([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, 1e-300, 5e-324])
    ys, xs = np.meshgrid(sp, sp)
    a = _atan2(ys, xs)
    ref = np.arctan2(ys.ravel(), xs.ravel())
    exact = (np.abs(ys.ravel()) == np.abs(xs.ravel())) | (ys.ravel() == 0) | (xs.ravel() == 0)
    exact |= np.isinf(ys.ravel()) | np.isinf(xs.ravel())
    np.testing.assert_array_equal(a[exact], ref[exact])
    np.testing.assert_array_equal(np.signbit(a[exact]), np.signbit(ref[exact]))
    assert _ulps(a, ref).max() <= 3.0
    assert np.isnan(_atan2([np.nan, 1.0, np.nan], [1.0, np.nan, np.nan])).all()
