"""The safety filter's per-tick arithmetic, compiled (numba): what ``SafetyFilter.filter``
runs by default (``backend="compiled"``).

It is the pure-Python filter in aircap.safety.filter (the reference, ``backend="python"``)
written out statement for statement over plain float64 / int64 arrays, in the same order
of floating-point operations, so the two agree to rounding (a differential Hypothesis
test, tests/test_safety_kernel.py, checks the command, the intervention kinds, amounts
and details). The reasoning (why each limit keeps the vehicle safe) is in that module's
docstring; the comments here only say where the layout or the code differs.

One call, four arrays, passed as the parts of one (:func:`make_buffer`), and that one by
its address (numba's dispatcher costs per argument: an empty kernel took 0.20 us with one
array argument, 0.37 with four, 0.64 with eight, warm, on this 2-core VM; SafetyFilter
calls the compiled overload's own wrapper, ``entry_point``, which skips the type dispatch:
0.09 / 0.18 us, and much less than the dispatcher with cold caches. An integer argument
costs that wrapper less again than an array, whose unboxing allocates a MemInfo per call,
and the views of an array made by ``carray`` count no references: see filter_kernel.)
The 2-D blocks (teammates, half-spaces, ...) are flat 1-D views indexed ``row * width +
column``: numba's reshape is a call per view per kernel call.

- ``fp`` (float64) and ``ip`` (int64), packed once in SafetyFilter.__init__ by
  :func:`pack_params`: the config's numbers (``P_*``), the fence segments, the exclusion
  circles, the grid's cells as CSR arrays (``I_*`` give the offsets), and the edges of
  the exact inside test; at fp's end, the label table (the one part the kernel writes:
  see ``LAB_M``);
- ``inp`` (float64): the call's inputs (``IN_*``: own state, command, person estimate,
  then ``TM_W`` numbers per teammate), written by the caller;
- ``out`` (float64): the safe command (heading frame) at 0..3, then ``REC_W`` numbers per
  intervention (kind code ``K_*``, amount, two label numbers) while the kernel works,
  rewritten at the end as 2 per intervention (an int64 record id, see ``ID_ALT``, and
  the amount), then the kernel's scratch (its size from :func:`out_size`).

The return value is the number of interventions (plus the ``RET_*`` flags), -2
(``RET_INVALID``) where the inputs fail the Python filter's checks (a non-finite sum, an
implausible own state), or -1 when the result overflowed (absurd but finite inputs): the
caller holds then, as the Python filter does. No Python
objects; no array is allocated on the common path (the rare exact-projection and
active-set paths allocate their few small ones).
"""

from __future__ import annotations

import math

import numpy as np
from numba import carray, njit, types
from numba.extending import intrinsic

# ---------------------------------------------------------------- fp: the config's numbers
(P_WMAX, P_VMAX, P_VZMAX, P_POT_ON, P_GAIN, P_CLAMP, P_PUSH, P_TMAX_AGE, P_NTHR, P_NINF,
 P_PTHR, P_PINF, P_ALT_M, P_FENCE_M, P_SHARE, P_DMIN, P_SEP_M, P_PMAX, P_PHEAD, P_PABOVE,
 P_RKO, P_PSTDK, P_PMARGIN, P_RXY, P_RZ, P_PASSES, P_T, P_LAG, P_BXY2, P_BZ2, P_BMIX2,
 P_VBOUND, P_AGE_RATE, P_REACH, P_VZBOUND, P_VXYBOUND, P_REACH_FENCE, P_ALT_HI, P_ALT_LO,
 P_GX0, P_GY0, P_GINV, P_ESC_SLACK) = range(43)
P_ROT = 43  # 8 (cos, sin) rotations about the vertical, then 3 (cos, sin) tilts
P_TILT = P_ROT + 16
P_N = P_TILT + 6  # the fence's arrays follow (offsets in ip)
SEG_W = 8  # ax, ay, dx, dy, 1/L^2, flip, nx0, ny0
CIRC_W = 3  # cx, cy, r (grid near-circles)
EDGE_W = 5  # xi, yi, yj, dx, dy (inside test)
RC_W = 3  # cx, cy, r^2 (inside test circles)

# ---------------------------------------------------------------- ip: counts and offsets
(I_HAS_FENCE, I_GNX, I_GNY, I_GOUT, I_HAS_INC, I_FMAX, I_SEG, I_CIRC, I_CELL_FLAG,
 I_CELL_SEG_PTR, I_CELL_SEG, I_CELL_CIRC_PTR, I_CELL_CIRC, I_N_EXC_C, I_EXC_C, I_N_EXC_P,
 I_EXC_P_PTR, I_N_INC_C, I_INC_C, I_N_INC_P, I_INC_P_PTR, I_EDGES, I_ID_SEG, I_ID_CIRC,
 I_ID_LAB, I_LAB, I_GMAP, I_LAB_GID) = range(28)
I_N = 28

# ---------------------------------------------------------------- inp: the call's inputs
(IN_NOW, IN_PX, IN_PY, IN_PZ, IN_VX, IN_VY, IN_VZ, IN_YAW, IN_HX, IN_HY, IN_HZ, IN_WR,
 IN_HAS_PERSON, IN_PP0, IN_PP1, IN_PP2, IN_PV0, IN_PV1, IN_PV2, IN_PSTD, IN_PT, IN_NT) = range(22)
IN_TM = 22
TM_W = 8  # position (3), velocity (3), age, "first" (the coincident split: 1.0 or 0.0)

# ---------------------------------------------------------------- out: command and records
OUT_REC = 4
REC_W = 4  # kind code, amount, label a, label b
(K_YAW, K_VXY, K_VZ, K_POT, K_BREACH, K_ACCEL, K_ALT, K_FENCE_SEG, K_FENCE_CIRC, K_SEP,
 K_SEP_HARD, K_PERSON, K_INFEASIBLE) = range(13)
CON_W = 7  # nx, ny, nz, bound, kind code, label a, label b

# ---------------------------------------------------------------- the records as returned
# After the arithmetic, each record (code, amount, a, b) is rewritten in place as
# (record id, amount), the id an int64 in the float64 slot: an index into the caller's
# tables of (kind, detail) (SafetyFilter builds the Interventions from them in C, with no
# per-record Python code). Ids: the codes K_YAW .. K_INFEASIBLE whose detail is fixed are
# their own ids; the altitude limits ID_ALT + (0 max, 1 min); fence segment i
# ip[I_ID_SEG] + i; exclusion circle k ip[I_ID_CIRC] + k (these "local" ids < ip[I_ID_LAB]).
# The id written is ip[ip[I_GMAP] + local id] for those (the caller's map into tables it
# may share between filters; packed as the identity), and ip[I_LAB_GID] + its row in the
# label table for a teammate's or the person's label (which carries the state's age).
ID_ALT = 13
ID_SEG = 15
# The label table, at fp[ip[I_LAB]:]: (count, first row inserted this call or -1, wrapped
# this call), then LAB_M rows (code, a, b), filled as labels are first seen (the caller
# formats each once); when full it starts over from row 0.
LAB_M = 64
BUF_HDR = 4  # make_buffer's header: the lengths of fp, ip, inp, out (int64 bits)
LAB_HDR = 3
# flags added to the returned record count (see filter_kernel)
RET_NEW_LABELS = 1 << 20
RET_INVALID = -2  # (returned alone) non-finite or implausible inputs: the caller holds
RET_LABELS_OVERFLOW = 1 << 21


def n_cons_max(fmax: int, nt: int) -> int:
    """Most half-spaces one call can make: the fence's (altitude 2 + a cell's segments and
    circles = ``fmax``), one per teammate, the person's two."""
    return fmax + nt + 2


def out_size(fmax: int, nt: int) -> int:
    """Length of ``out`` for ``fmax`` fence limits and up to ``nt`` teammates (the layout
    :func:`filter_kernel` carves its scratch from)."""
    nc = n_cons_max(fmax, nt)
    npts = 2 * fmax + fmax * (fmax - 1) // 2
    return OUT_REC + REC_W * (7 + nc) + CON_W * (fmax + nt + nc) + 2 * nc + 3 * fmax \
        + 4 * npts


def pack_params(k, extra, esc_slack, rotations, tilts, grid, segs, fence, inside_parts):
    """(fp, ip) for :func:`filter_kernel`. ``k``: SafetyFilter._k (the config numbers in
    filter()'s order); ``extra``: the derived numbers (lag ... alt_lo, in P_ order);
    ``grid``: the filter's _Grid or None; ``segs``: SafetyFilter._segs; ``inside_parts``:
    (exclusion circles (cx, cy, r^2), exclusion polygons' edges, inclusion circles,
    inclusion polygons' edges, has_inclusion) as filter._inside_parts builds them."""
    head = [float(v) for v in k] + [float(v) for v in extra]
    if grid is not None and grid.nx:
        head += [grid.x0, grid.y0, grid.inv]
    else:
        head += [0.0, 0.0, 1.0]
    head.append(float(esc_slack))
    for c, s in (*rotations, *tilts):
        head += [c, s]
    if len(head) != P_N or len(rotations) != 8 or len(tilts) != 3:
        raise ValueError("pack_params: the config numbers do not match the kernel's layout")
    fl = list(head)
    ii = [0] * I_N
    ii[I_HAS_FENCE] = 1 if fence is not None else 0
    ii[I_SEG] = len(fl)
    for s in segs:
        fl += [float(v) for v in s[:SEG_W]]
    circles = tuple(fence.exclusion_circles) if fence is not None else ()
    ii[I_CIRC] = len(fl)
    for cx, cy, r in circles:
        fl += [float(cx), float(cy), float(r)]
    exc_c, exc_p, inc_c, inc_p, has_inc = inside_parts
    ii[I_HAS_INC] = 1 if has_inc else 0
    ii[I_N_EXC_C] = len(exc_c)
    ii[I_EXC_C] = len(fl)
    for c in exc_c:
        fl += [float(v) for v in c]
    ii[I_N_INC_C] = len(inc_c)
    ii[I_INC_C] = len(fl)
    for c in inc_c:
        fl += [float(v) for v in c]
    # polygons' edges, one list; each polygon is a range of it (CSR in ip)
    ii[I_EDGES] = len(fl)
    edges_n = 0
    ptrs = []
    for polys in (exc_p, inc_p):
        p = [edges_n]
        for es in polys:
            for e in es:
                fl += [float(v) for v in e]
            edges_n += len(es)
            p.append(edges_n)
        ptrs.append(p)
    ii[I_N_EXC_P] = len(exc_p)
    ii[I_N_INC_P] = len(inc_p)
    ii[I_EXC_P_PTR] = len(ii)
    ii += ptrs[0]
    ii[I_INC_P_PTR] = len(ii)
    ii += ptrs[1]
    # the grid's cells as CSR arrays
    fmax_cell = 0
    if grid is not None and grid.nx:
        ii[I_GNX], ii[I_GNY] = grid.nx, grid.ny
        ii[I_GOUT] = grid.outside[0]
        flags, sptr, sidx, cptr, cidx = [], [0], [], [0], []
        for (flag, _ss, _cc), si, ci in zip(grid.cells, grid.cell_segs, grid.cell_circles):
            flags.append(flag)
            sidx += si
            sptr.append(len(sidx))
            cidx += ci
            cptr.append(len(cidx))
            fmax_cell = max(fmax_cell, len(si) + len(ci))
        for key, arr in ((I_CELL_FLAG, flags), (I_CELL_SEG_PTR, sptr), (I_CELL_SEG, sidx),
                         (I_CELL_CIRC_PTR, cptr), (I_CELL_CIRC, cidx)):
            ii[key] = len(ii)
            ii += arr
    else:
        ii[I_GNX] = ii[I_GNY] = 0
        ii[I_GOUT] = -1
        for key in (I_CELL_FLAG, I_CELL_SEG_PTR, I_CELL_SEG, I_CELL_CIRC_PTR, I_CELL_CIRC):
            ii[key] = len(ii)
    ii[I_FMAX] = 2 + fmax_cell
    ii[I_ID_SEG] = ID_SEG
    ii[I_ID_CIRC] = ID_SEG + len(segs)
    ii[I_ID_LAB] = ID_SEG + len(segs) + len(circles)
    ii[I_LAB] = len(fl)
    ii[I_GMAP] = len(ii)
    ii += list(range(ii[I_ID_LAB]))
    ii[I_LAB_GID] = ii[I_ID_LAB]
    fl += [0.0, -1.0, 0.0] + [0.0] * (3 * LAB_M)
    return np.array(fl, dtype=np.float64), np.array(ii, dtype=np.int64)


# ====================================================================== the kernel
@njit(cache=True, inline="always")
def _rec(out, n, code, amount, a, b):
    o = OUT_REC + REC_W * n
    out[o] = code
    out[o + 1] = amount
    out[o + 2] = a
    out[o + 3] = b
    return n + 1


@njit(cache=True, inline="always")
def _speed_limits(ux, uy, uz, vmax, vzmax):
    """The horizontal and vertical speed limits on a command (no record: the callers
    record them where the Python filter does)."""
    sp = math.hypot(ux, uy)
    if sp > vmax:
        ux *= vmax / sp
        uy *= vmax / sp
    if uz > vzmax:
        uz = vzmax
    elif uz < -vzmax:
        uz = -vzmax
    return ux, uy, uz


@njit(cache=True, inline="always")
def _alt_bound(D, bz2, T, vzmax):
    """The altitude limit's bound on the vertical command for stop-point clearance D (the
    stopping-distance cap, capped at vzmax), as the Python filter computes it for either
    limit."""
    b = -_cap(D, bz2, T)
    return vzmax if b > vzmax else b


@njit(cache=True, inline="always")
def _con(C, i, nx, ny, nz, b, code, a, lb):
    C[i * CON_W + 0] = nx
    C[i * CON_W + 1] = ny
    C[i * CON_W + 2] = nz
    C[i * CON_W + 3] = b
    C[i * CON_W + 4] = code
    C[i * CON_W + 5] = a
    C[i * CON_W + 6] = lb
    return i + 1


@njit(cache=True, inline="always")
def _resid(C, i, ux, uy, uz):
    """Row i of the half-spaces C (CON_W numbers a row): its bound minus n.u (> 0: u
    violates it)."""
    o = i * CON_W
    return C[o + 3] - (C[o] * ux + C[o + 1] * uy + C[o + 2] * uz)


@njit(cache=True, inline="always")
def _ndot(C, i, j):
    """The dot product of the normals of rows i and j of C."""
    a = i * CON_W
    b = j * CON_W
    return C[a] * C[b] + C[a + 1] * C[b + 1] + C[a + 2] * C[b + 2]


@njit(cache=True, inline="always")
def _cap(D, b2, T):
    # filter._cap; min(a, b) as Python's: b if b < a else a
    if D >= 0.0:
        s = math.sqrt(b2 * D)
        t = D / T
        return t if t < s else s
    s = math.sqrt(-b2 * D)
    t = -D / T
    return -(t if t < s else s)


@njit(cache=True)
def _potential(d, d_thr, d_inf, gain, clamp):
    # aircap.safety.potential.potential
    if not d < d_thr:
        return 0.0
    span = d_thr - d_inf
    z = (math.pi / 2) * (d - d_inf) / span
    if not z > 1e-3:  # max(_Z_MIN, z)
        z = 1e-3
    v = gain * (math.pi / 2) / span * (1.0 / math.tan(z) + z - math.pi / 2)
    m = 0.0 if 0.0 > v else v
    return clamp if clamp < m else m


@njit(cache=True)
def _crossings(x, y, fp, e0, e1):
    inside = False
    for e in range(e0, e1):
        o = e * EDGE_W
        xi = fp[o]
        yi = fp[o + 1]
        yj = fp[o + 2]
        if (yi > y) != (yj > y) and x < fp[o + 3] * (y - yi) / fp[o + 4] + xi:
            inside = not inside
    return inside


@njit(cache=True)
def _inside(x, y, fp, ip):
    # filter._inside_test's inside()
    o = ip[I_EXC_C]
    for i in range(ip[I_N_EXC_C]):
        q = o + RC_W * i
        if (x - fp[q]) ** 2 + (y - fp[q + 1]) ** 2 < fp[q + 2]:
            return False
    eo = ip[I_EDGES]
    pp = ip[I_EXC_P_PTR]
    for i in range(ip[I_N_EXC_P]):
        if _crossings(x, y, fp[eo:], ip[pp + i], ip[pp + i + 1]):
            return False
    if ip[I_HAS_INC] == 0:
        return True
    o = ip[I_INC_C]
    for i in range(ip[I_N_INC_C]):
        q = o + RC_W * i
        if (x - fp[q]) ** 2 + (y - fp[q + 1]) ** 2 <= fp[q + 2]:
            return True
    pp = ip[I_INC_P_PTR]
    for i in range(ip[I_N_INC_P]):
        if _crossings(x, y, fp[eo:], ip[pp + i], ip[pp + i + 1]):
            return True
    return False


@njit(cache=True)
def _person_limits(px, py, pz, vx, vy, vz, pp0, pp1, vp, R0, top0, infl, sig, margin, vmax,
                   vzmax, fp):
    """SafetyFilter._person_limits: (has_env, env (4), has_core, core (4))."""
    lag = fp[P_LAG]
    T = fp[P_T]
    far = fp[P_REACH] + fp[P_VBOUND]
    vbn = -fp[P_VBOUND]
    hxr = px - pp0
    hyr = py - pp1
    rh = math.hypot(hxr, hyr)
    if rh > 1e-9:
        ex = hxr / rh
        ey = hyr / rh
    else:
        ex = 1.0
        ey = 0.0
    has_env = False
    e0 = e1 = e2 = e3 = 0.0
    for layer in range(2):
        if layer == 0:
            R = R0 + infl
            top = top0 + infl
            m = margin
        else:
            R = R0 + sig
            top = top0 + sig
            m = 0.0
        if pz > top and rh <= R:
            nx, ny, nz, rho = 0.0, 0.0, 1.0, pz - top
        elif pz > top:
            a = rh - R
            bb = pz - top
            rho = math.hypot(a, bb)
            nx, ny, nz = ex * a / rho, ey * a / rho, bb / rho
        elif rh < R and top - pz < R - rh:
            nx, ny, nz, rho = 0.0, 0.0, 1.0, pz - top
        else:
            nx, ny, nz, rho = ex, ey, 0.0, rh - R
        nxy = math.hypot(nx, ny)
        D = rho + lag * (nx * vx + ny * vy + nz * vz - vp * nxy) - m
        ok = False
        b = 0.0
        if D < far:
            if nz * nz < 1e-6:
                b2 = fp[P_BXY2]
            elif nxy < 1e-3:
                b2 = fp[P_BZ2]
            else:
                b2 = fp[P_BMIX2]
            x = -_cap(D, b2, T) + vp * nxy
            y = vmax * nxy + vzmax * abs(nz)
            b = y if y < x else x
            ok = b > vbn
        if layer == 0:
            if not ok:
                return False, 0.0, 0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0
            has_env = True
            e0, e1, e2, e3 = nx, ny, nz, b
        else:
            return has_env, e0, e1, e2, e3, ok, nx, ny, nz, b
    return False, 0.0, 0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0  # not reached


@njit(cache=True)
def _escape_plane(env, core, has_core, F, nF, hs, pts, feas, px, py, pz, vx, vy, vz, pp0, pp1,
                  vp, R_env, top_env, margin, R_core, top_core, vmax, vzmax, fp):
    """SafetyFilter._escape_plane over the fence block F[:nF]. Returns (changed, has_env,
    env (4), has_core, core (4)); unchanged: the caller keeps its env / core."""
    nh = 0
    hi_z = vzmax
    for i in range(nF):
        kind = F[i * CON_W + 4]
        if kind == K_FENCE_SEG or kind == K_FENCE_CIRC:
            hs[nh * 3 + 0] = F[i * CON_W + 0]
            hs[nh * 3 + 1] = F[i * CON_W + 1]
            hs[nh * 3 + 2] = F[i * CON_W + 3]
            nh += 1
        elif kind == K_ALT and F[i * CON_W + 2] < 0.0 and -F[i * CON_W + 3] < hi_z:
            hi_z = -F[i * CON_W + 3]
    V = vmax
    V2 = V * V * (1.0 + 1e-9)
    npt = 0
    for i in range(nh):
        ax = hs[i * 3 + 0]
        ay = hs[i * 3 + 1]
        ab = hs[i * 3 + 2]
        if -V < ab < V:
            r = math.sqrt(V * V - ab * ab)
            pts[npt * 2 + 0] = ab * ax - r * ay
            pts[npt * 2 + 1] = ab * ay + r * ax
            pts[(npt + 1) * 2 + 0] = ab * ax + r * ay
            pts[(npt + 1) * 2 + 1] = ab * ay - r * ax
            npt += 2
        for j in range(i + 1, nh):
            cx = hs[j * 3 + 0]
            cy = hs[j * 3 + 1]
            cb = hs[j * 3 + 2]
            det = ax * cy - ay * cx
            if det > 1e-12 or det < -1e-12:
                x = (ab * cy - cb * ay) / det
                y = (ax * cb - ab * cx) / det
                if x * x + y * y <= V2:
                    pts[npt * 2 + 0] = x
                    pts[npt * 2 + 1] = y
                    npt += 1
    nfeas = 0
    for p in range(npt):
        x = pts[p * 2 + 0]
        y = pts[p * 2 + 1]
        good = True
        for i in range(nh):
            if hs[i * 3 + 0] * x + hs[i * 3 + 1] * y < hs[i * 3 + 2] - 1e-9:
                good = False
                break
        if good:
            feas[nfeas * 2 + 0] = x
            feas[nfeas * 2 + 1] = y
            nfeas += 1
    if nfeas == 0:
        for i in range(nh):
            if hs[i * 3 + 2] > -V:
                return False, False, env, False, core

    if has_core:
        n00, n01, n02 = core[0], core[1], core[2]
    else:
        n00, n01, n02 = env[0], env[1], env[2]
    ex, ey = n00, n01
    exy = math.hypot(ex, ey)
    if exy > 1e-9:
        ex, ey = ex / exy, ey / exy
    else:
        ex, ey = px - pp0, py - pp1
        exy = math.hypot(ex, ey)
        if exy > 1e-9:
            ex, ey = ex / exy, ey / exy
        else:
            ex, ey = 1.0, 0.0
    dxp = px - pp0
    dyp = py - pp1
    dzc = pz - top_core
    dze = pz - top_env
    lag = fp[P_LAG]
    T = fp[P_T]
    best = -1
    best_c = -math.inf
    best_e = -math.inf
    b_env = 0.0
    b_core = 0.0
    bn0 = bn1 = bn2 = 0.0
    D0 = 0.0
    for ci in range(12):
        if ci == 0:
            nx, ny, nz = n00, n01, n02
            nxy = math.hypot(n00, n01)
        elif ci <= 8:
            ca = fp[P_ROT + 2 * (ci - 1)]
            sa = fp[P_ROT + 2 * (ci - 1) + 1]
            nx, ny, nz, nxy = ca * ex - sa * ey, sa * ex + ca * ey, 0.0, 1.0
        else:
            ce = fp[P_TILT + 2 * (ci - 9)]
            se = fp[P_TILT + 2 * (ci - 9) + 1]
            nx, ny, nz, nxy = ce * ex, ce * ey, se, ce
        base = nx * dxp + ny * dyp
        w = lag * (nx * vx + ny * vy + nz * vz - vp * nxy)
        Dc = base - R_core * nxy + nz * dzc + w
        if ci == 0:
            D0 = Dc
        elif Dc < 0.0 and Dc < D0:
            continue
        r = -math.inf
        if nxy > 1e-12:
            k = V / nxy
            ux = nx * k
            uy = ny * k
            good = True
            for i in range(nh):
                if hs[i * 3 + 0] * ux + hs[i * 3 + 1] * uy < hs[i * 3 + 2] - 1e-9:
                    good = False
                    break
            if good:
                r = V * nxy
        if r == -math.inf:
            if nfeas > 0:
                for p in range(nfeas):
                    t = nx * feas[p * 2 + 0] + ny * feas[p * 2 + 1]
                    if t > r:
                        r = t
            else:
                r = 0.0
        r += nz * hi_z
        if nz * nz < 1e-6:
            b2 = fp[P_BXY2]
        elif nxy < 1e-3:
            b2 = fp[P_BZ2]
        else:
            b2 = fp[P_BMIX2]
        bmax = vmax * nxy + vzmax * nz
        bc = -_cap(Dc, b2, T) + vp * nxy
        if bmax < bc:
            bc = bmax
        sc = r - bc
        if sc > 0.0:
            sc = 0.0
        if sc < best_c:
            continue
        De = base - R_env * nxy + nz * dze + w - margin
        be = -_cap(De, b2, T) + vp * nxy
        if bmax < be:
            be = bmax
        se_ = r - be
        if sc > best_c or se_ > best_e:
            best_c = sc
            best_e = se_
            best = ci
            b_env = be
            b_core = bc
            bn0, bn1, bn2 = nx, ny, nz
    if best <= 0:
        return False, False, env, False, core
    vb = -fp[P_VBOUND]
    return (True, b_env > vb, (bn0, bn1, bn2, b_env), b_core > vb, (bn0, bn1, bn2, b_core))


@njit(cache=True)
def _top(amounts, n, S, kmax):
    """Indices of the (at most kmax) largest positive amounts, largest first, ties in index
    order (Python's stable sorted(..., reverse=True) / key=-amount), into S; their count."""
    m = 0
    for _ in range(kmax):
        best = -1
        for i in range(n):
            if amounts[i] > 0.0:
                taken = False
                for q in range(m):
                    if S[q] == i:
                        taken = True
                        break
                if not taken and (best < 0 or amounts[i] > amounts[best]):
                    best = i
        if best < 0:
            break
        S[m] = best
        m += 1
    return m


@njit(cache=True)
def _feasible(C, nc, ux, uy, uz, vmax, vzmax):
    if ux * ux + uy * uy > (vmax + 1e-9) ** 2 or abs(uz) > vzmax + 1e-9:
        return False
    for i in range(nc):
        if _resid(C, i, ux, uy, uz) > 1e-9:
            return False
    return True


@njit(cache=True)
def _kkt(u0x, u0y, u0z, C, nc, S, k, vmax, vzmax, amounts):
    """filter._kkt on C[S[:k]]: (ok, ux, uy, uz); on success amounts holds the
    multipliers (0 off S)."""
    ux, uy, uz = u0x, u0y, u0z
    l0 = l1 = l2 = 0.0
    if k == 1:
        a = S[0]
        l0 = _resid(C, a, ux, uy, uz)
    elif k == 2:
        a = S[0]
        c = S[1]
        r0 = _resid(C, a, ux, uy, uz)
        r1 = _resid(C, c, ux, uy, uz)
        g12 = _ndot(C, a, c)
        det = 1.0 - g12 * g12
        if det < 1e-12:
            return False, ux, uy, uz
        l0 = (r0 - g12 * r1) / det
        l1 = (r1 - g12 * r0) / det
    elif k == 3:
        a = S[0]
        c = S[1]
        e = S[2]
        r0 = _resid(C, a, ux, uy, uz)
        r1 = _resid(C, c, ux, uy, uz)
        r2 = _resid(C, e, ux, uy, uz)
        b_ = _ndot(C, a, c)
        c_ = _ndot(C, a, e)
        f_ = _ndot(C, c, e)
        c1 = 1.0 - f_ * f_
        c2 = b_ - f_ * c_
        c3 = b_ * f_ - c_
        det = c1 - b_ * c2 + c_ * c3
        if abs(det) < 1e-12:
            return False, ux, uy, uz
        l0 = (r0 * c1 - b_ * (r1 - f_ * r2) + c_ * (r1 * f_ - r2)) / det
        l1 = ((r1 - f_ * r2) - r0 * c2 + c_ * (b_ * r2 - r1 * c_)) / det
        l2 = ((r2 - r1 * f_) - b_ * (b_ * r2 - r1 * c_) + r0 * c3) / det
    else:
        return False, ux, uy, uz
    for q in range(k):
        lq = l0 if q == 0 else (l1 if q == 1 else l2)
        if lq < -1e-12:
            return False, ux, uy, uz
        i = S[q]
        ux += lq * C[i * CON_W + 0]
        uy += lq * C[i * CON_W + 1]
        uz += lq * C[i * CON_W + 2]
    if not _feasible(C, nc, ux, uy, uz, vmax, vzmax):
        return False, ux, uy, uz
    for i in range(nc):
        amounts[i] = 0.0
    for q in range(k):
        amounts[S[q]] = l0 if q == 0 else (l1 if q == 1 else l2)
    return True, ux, uy, uz


@njit(cache=True)
def _exact_projection(u0x, u0y, u0z, C, nc, amounts, vmax, vzmax):
    """filter._exact_projection: (ok, ux, uy, uz); on success amounts holds the
    multipliers. (Rare path: its few small arrays are allocated here.)"""
    acted = np.empty(4, dtype=np.int64)
    m = _top(amounts, nc, acted, 4)
    R = np.empty(4)
    G = np.empty((4, 4))
    for p in range(m):
        i = acted[p]
        R[p] = _resid(C, i, u0x, u0y, u0z)
        for q in range(m):
            j = acted[q]
            G[p, q] = _ndot(C, i, j)
    S = np.empty(3, dtype=np.int64)
    for k in range(1, 4):
        # combinations(range(m), k) in lexicographic order
        if m < k:
            continue
        for q in range(k):
            S[q] = q
        while True:
            l0 = l1 = l2 = 0.0
            ok = True
            if k == 1:
                l0 = R[S[0]]
            elif k == 2:
                p, q = S[0], S[1]
                g11, g12, g22 = G[p, p], G[p, q], G[q, q]
                det = g11 * g22 - g12 * g12
                if abs(det) < 1e-12:
                    ok = False
                else:
                    l0 = (g22 * R[p] - g12 * R[q]) / det
                    l1 = (g11 * R[q] - g12 * R[p]) / det
            else:
                p, q, t = S[0], S[1], S[2]
                a_, b_, c_ = G[p, p], G[p, q], G[p, t]
                e_, f_, i_ = G[q, q], G[q, t], G[t, t]
                c1 = e_ * i_ - f_ * f_
                c2 = b_ * i_ - f_ * c_
                c3 = b_ * f_ - e_ * c_
                det = a_ * c1 - b_ * c2 + c_ * c3
                if abs(det) < 1e-12:
                    ok = False
                else:
                    r0, r1, r2 = R[p], R[q], R[t]
                    l0 = (r0 * c1 - b_ * (r1 * i_ - f_ * r2) + c_ * (r1 * f_ - e_ * r2)) / det
                    l1 = (a_ * (r1 * i_ - f_ * r2) - r0 * c2 + c_ * (b_ * r2 - r1 * c_)) / det
                    l2 = (a_ * (e_ * r2 - r1 * f_) - b_ * (b_ * r2 - r1 * c_) + r0 * c3) / det
            if ok:
                mn = l0  # min(lam) as Python's
                if k > 1 and l1 < mn:
                    mn = l1
                if k > 2 and l2 < mn:
                    mn = l2
                ok = not mn < -1e-12
            if ok:
                ux, uy, uz = u0x, u0y, u0z
                for q in range(k):
                    lq = l0 if q == 0 else (l1 if q == 1 else l2)
                    i = acted[S[q]]
                    ux += lq * C[i * CON_W + 0]
                    uy += lq * C[i * CON_W + 1]
                    uz += lq * C[i * CON_W + 2]
                if _feasible(C, nc, ux, uy, uz, vmax, vzmax):
                    for i in range(nc):
                        amounts[i] = 0.0
                    for q in range(k):
                        amounts[acted[S[q]]] = l0 if q == 0 else (l1 if q == 1 else l2)
                    return True, ux, uy, uz
            # next combination
            q = k - 1
            while q >= 0 and S[q] == q + m - k:
                q -= 1
            if q < 0:
                break
            S[q] += 1
            for r in range(q + 1, k):
                S[r] = S[r - 1] + 1
    return False, u0x, u0y, u0z


def make_buffer(fp, ip, n_inp: int, n_out: int) -> np.ndarray:
    """The one float64 array :func:`filter_kernel` takes: ``BUF_HDR`` int64 lengths (fp,
    ip, inp, out), then fp, ip (int64 bits), inp (n_inp) and out (n_out)."""
    nf, ni = len(fp), len(ip)
    buf = np.zeros(BUF_HDR + nf + ni + n_inp + n_out)
    buf[:BUF_HDR].view(np.int64)[:] = (nf, ni, n_inp, n_out)
    buf[BUF_HDR:BUF_HDR + nf] = fp
    buf[BUF_HDR + nf:BUF_HDR + nf + ni].view(np.int64)[:] = ip
    return buf


def buffer_views(buf: np.ndarray):
    """(fp, ip, inp, out): views of the parts of a :func:`make_buffer` array."""
    nf, ni, n_inp, n_out = (int(x) for x in buf[:BUF_HDR].view(np.int64))
    a = BUF_HDR
    b = a + nf
    c = b + ni
    d = c + n_inp
    return buf[a:b], buf[b:c].view(np.int64), buf[c:d], buf[d:d + n_out]


@intrinsic
def _f64_at(typingctx, addr):
    """An integer address as a float64 pointer (for ``carray``)."""
    if not isinstance(addr, types.Integer):
        return None
    sig = types.CPointer(types.float64)(addr)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

    return sig, codegen


@njit(cache=True)
def filter_kernel(addr):
    """SafetyFilter.filter's arithmetic on the arrays of one :func:`make_buffer` array,
    given by its data address (``buf.ctypes.data``; the caller keeps the array alive and
    passes no other address). Why an address, not the array: numba's wrapper unboxes an
    array argument with a MemInfo allocated per call, and every view of it then counts
    references with atomic operations; an array made here by ``carray`` has none (measured
    in the bench loop: the in-loop call got faster)."""
    h = carray(_f64_at(addr), BUF_HDR).view(np.int64)
    a = BUF_HDR
    b = a + h[0]
    c = b + h[1]
    d = c + h[2]
    buf = carray(_f64_at(addr), d + h[3])
    return _filter(buf[a:b], buf[b:c].view(np.int64), buf[c:d], buf[d:d + h[3]])


@njit(cache=True)
def _filter(fp, ip, inp, out):
    """SafetyFilter.filter's arithmetic (see the module docstring for the arrays)."""
    wmax = fp[P_WMAX]
    vmax = fp[P_VMAX]
    vzmax = fp[P_VZMAX]
    tmax_age = fp[P_TMAX_AGE]
    alt_m = fp[P_ALT_M]
    fence_m = fp[P_FENCE_M]
    share = fp[P_SHARE]
    dmin = fp[P_DMIN]
    sep_m = fp[P_SEP_M]
    rxy = fp[P_RXY]
    rz_ = fp[P_RZ]
    passes = int(fp[P_PASSES])
    T = fp[P_T]
    lag = fp[P_LAG]
    bxy2 = fp[P_BXY2]

    now = inp[IN_NOW]
    px = inp[IN_PX]
    py = inp[IN_PY]
    pz = inp[IN_PZ]
    vx = inp[IN_VX]
    vy = inp[IN_VY]
    vz = inp[IN_VZ]
    yaw = inp[IN_YAW]
    hx = inp[IN_HX]
    hy = inp[IN_HY]
    hz = inp[IN_HZ]
    wr = inp[IN_WR]
    has_person = inp[IN_HAS_PERSON] != 0.0
    nt = int(inp[IN_NT])
    tm = inp[IN_TM:IN_TM + TM_W * nt]
    pp0 = inp[IN_PP0]
    pp1 = inp[IN_PP1]
    pp2 = inp[IN_PP2]

    # --- the input checks (filter._filter_python's: one isfinite over each sum, in the
    # same order of additions; then the plausibility of the own state): -2 where they fail
    ok = math.isfinite(now + px + py + pz + vx + vy + vz + yaw + hx + hy + hz + wr)
    for j in range(nt):
        if ok:
            o = j * TM_W
            ok = math.isfinite(tm[o] + tm[o + 1] + tm[o + 2] + tm[o + 3] + tm[o + 4] + tm[o + 5]
                               + tm[o + 6])
    if ok and has_person:
        ok = math.isfinite(pp0 + pp1 + pp2 + inp[IN_PV0] + inp[IN_PV1] + inp[IN_PV2]
                           + inp[IN_PT])
    if not (ok and -1e6 < px < 1e6 and -1e6 < py < 1e6 and -1e6 < pz < 1e6 and
            vx * vx + vy * vy + vz * vz < 1e4):
        return RET_INVALID

    # scratch (layout: out_size)
    fmax = ip[I_FMAX]
    nc_max = fmax + nt + 2  # n_cons_max
    npts = 2 * fmax + fmax * (fmax - 1) // 2
    o = OUT_REC + REC_W * (7 + nc_max)
    F = out[o:o + CON_W * fmax]
    o += CON_W * fmax
    Sb = out[o:o + CON_W * nt]
    o += CON_W * nt
    C = out[o:o + CON_W * nc_max]
    o += CON_W * nc_max
    amounts = out[o:o + nc_max]
    o += nc_max
    sel = out[o:o + nc_max]  # the active-set guess (indices as floats)
    o += nc_max
    hs = out[o:o + 3 * fmax]
    o += 3 * fmax
    pts = out[o:o + 2 * npts]
    o += 2 * npts
    feas = out[o:o + 2 * npts]

    n = 0
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    ux = cy * hx - sy * hy
    uy = sy * hx + cy * hy
    uz = hz

    # --- yaw rate and speed limits
    if wr > wmax or wr < -wmax:
        w2 = wmax if wr > 0 else -wmax
        n = _rec(out, n, K_YAW, abs(wr - w2), 0.0, 0.0)
        wr = w2
    sp = math.hypot(ux, uy)
    if sp > vmax:
        k = vmax / sp
        ux *= k
        uy *= k
        n = _rec(out, n, K_VXY, sp - vmax, 0.0, 0.0)
    if uz > vzmax or uz < -vzmax:
        z2 = vzmax if uz > 0 else -vzmax
        n = _rec(out, n, K_VZ, abs(uz - z2), 0.0, 0.0)
        uz = z2

    # --- soft push: the reference's potential field
    if fp[P_POT_ON] != 0.0:
        nthr = fp[P_NTHR]
        pushk = fp[P_PUSH]
        fx = fy = fz = 0.0
        for j in range(nt):
            ta = tm[j * TM_W + 6]
            a_ = ta if 0.0 < ta < tmax_age else (0.0 if ta <= 0.0 else tmax_age)
            dx = px - tm[j * TM_W + 0] - tm[j * TM_W + 3] * a_
            dy = py - tm[j * TM_W + 1] - tm[j * TM_W + 4] * a_
            dz = pz - tm[j * TM_W + 2] - tm[j * TM_W + 5] * a_
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < nthr and d > 1e-9:
                f = _potential(d, nthr, fp[P_NINF], fp[P_GAIN], fp[P_CLAMP]) * (pushk / d)
                fx += f * dx
                fy += f * dy
                fz += f * dz
        if has_person:
            pthr = fp[P_PTHR]
            dx, dy, dz = px - pp0, py - pp1, pz - pp2
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < pthr and d > 1e-9:
                f = _potential(d, pthr, fp[P_PINF], fp[P_GAIN], fp[P_CLAMP]) * (pushk / d)
                fx += f * dx
                fy += f * dy
                fz += f * dz
        if fx != 0.0 or fy != 0.0 or fz != 0.0:
            ux += fx
            uy += fy
            uz += fz
            n = _rec(out, n, K_POT, math.sqrt(fx * fx + fy * fy + fz * fz), 0.0, 0.0)

    # --- constraints n.u >= bound: the fence block F, then the teammates' block Sb
    vb = -fp[P_VBOUND]
    nF = 0
    if ip[I_HAS_FENCE] != 0:
        qz = pz + lag * vz
        bz2 = fp[P_BZ2]
        vzb = fp[P_VZBOUND]
        b = _alt_bound(fp[P_ALT_HI] - qz - alt_m, bz2, T, vzmax)
        if b > vzb:
            nF = _con(F, nF, 0.0, 0.0, -1.0, b, K_ALT, 0.0, 0.0)
        b = _alt_bound(qz - fp[P_ALT_LO] - alt_m, bz2, T, vzmax)
        if b > vzb:
            nF = _con(F, nF, 0.0, 0.0, 1.0, b, K_ALT, 1.0, 0.0)
        gnx = ip[I_GNX]
        gny = ip[I_GNY]
        gxf = (px - fp[P_GX0]) * fp[P_GINV]
        gyf = (py - fp[P_GY0]) * fp[P_GINV]
        s0 = s1 = c0 = c1 = 0
        if gxf >= 0.0 and gyf >= 0.0 and gxf < gnx and gyf < gny:
            cell = int(gxf) * gny + int(gyf)
            inside_f = ip[ip[I_CELL_FLAG] + cell]
            s0 = ip[ip[I_CELL_SEG_PTR] + cell]
            s1 = ip[ip[I_CELL_SEG_PTR] + cell + 1]
            c0 = ip[ip[I_CELL_CIRC_PTR] + cell]
            c1 = ip[ip[I_CELL_CIRC_PTR] + cell + 1]
        else:
            inside_f = ip[I_GOUT]
        if inside_f < 0:
            inside = _inside(px, py, fp, ip)
        else:
            inside = inside_f != 0
        if inside:
            vb_xy = fp[P_VXYBOUND]
            reach = fp[P_REACH_FENCE]
            so = ip[I_CELL_SEG]
            for q in range(s0, s1):
                si = ip[so + q]
                g = ip[I_SEG] + SEG_W * si
                ax = fp[g]
                ay = fp[g + 1]
                dx = fp[g + 2]
                dy = fp[g + 3]
                iL2 = fp[g + 4]
                flip = fp[g + 5]
                nx0 = fp[g + 6]
                ny0 = fp[g + 7]
                t = ((px - ax) * dx + (py - ay) * dy) * iL2
                mid = 0.0 < t < 1.0
                t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
                rx, ry = px - ax - t * dx, py - ay - t * dy
                rho = math.hypot(rx, ry)
                if mid and rho < flip and rx * nx0 + ry * ny0 < 0.0:
                    nx, ny, rho = nx0, ny0, -rho
                elif rho > 1e-9:
                    nx, ny = rx / rho, ry / rho
                else:
                    nx, ny = nx0, ny0
                D = rho + lag * (nx * vx + ny * vy) - fence_m
                if D > reach:
                    continue
                b = -_cap(D, bxy2, T)
                if b > vb_xy:
                    nF = _con(F, nF, nx, ny, 0.0, b, K_FENCE_SEG, float(si), 0.0)
            co = ip[I_CELL_CIRC]
            for q in range(c0, c1):
                kc = ip[co + q]
                g = ip[I_CIRC] + CIRC_W * kc
                rx, ry = px - fp[g], py - fp[g + 1]
                dc = math.hypot(rx, ry)
                if dc > 1e-9:
                    nx, ny = rx / dc, ry / dc
                else:
                    nx, ny = 1.0, 0.0
                D = dc - fp[g + 2] + lag * (nx * vx + ny * vy) - fence_m
                b = -_cap(D, bxy2, T)
                if b > vb_xy:
                    nF = _con(F, nF, nx, ny, 0.0, b, K_FENCE_CIRC, float(kc), 0.0)
        else:
            n = _rec(out, n, K_BREACH, 0.0, 0.0, 0.0)

    nS = 0
    if nt > 0:
        bmix2 = fp[P_BMIX2]
        age_rate = fp[P_AGE_RATE]
        far = fp[P_REACH] + fp[P_VBOUND]
        for j in range(nt):
            ta = tm[j * TM_W + 6]
            age = ta if ta > 0.0 else 0.0
            if age > tmax_age:
                age = tmax_age
            infl = age_rate * age
            tv0 = tm[j * TM_W + 3]
            tv1 = tm[j * TM_W + 4]
            tv2 = tm[j * TM_W + 5]
            rx = px - tm[j * TM_W + 0] - tv0 * age
            ry = py - tm[j * TM_W + 1] - tv1 * age
            rz = pz - tm[j * TM_W + 2] - tv2 * age
            rho = math.sqrt(rx * rx + ry * ry + rz * rz)
            if rho - dmin - infl > far:
                continue
            if rho > 1e-9:
                nx, ny, nz = rx / rho, ry / rho, rz / rho
            elif tm[j * TM_W + 7] != 0.0:
                nx, ny, nz = 1.0, 0.0, 0.0
            else:
                nx, ny, nz = -1.0, 0.0, 0.0
            w = nx * (vx - tv0) + ny * (vy - tv1) + nz * (vz - tv2)
            D = rho + lag * w - dmin - sep_m - infl
            b2 = bxy2 if nz * nz < 1e-6 else bmix2
            b = -share * _cap(D, b2, T)
            bm = vmax * math.hypot(nx, ny) + vzmax * abs(nz)
            if bm < b:
                b = bm
            if rho < dmin + infl:
                nS = _con(Sb, nS, nx, ny, nz, b if b >= 0.0 else 0.0, K_SEP_HARD, float(j), age)
            elif b > vb:
                nS = _con(Sb, nS, nx, ny, nz, b, K_SEP, float(j), age)

    # --- person: env goes between the separation and the fence blocks, core last
    has_env = False
    has_core = False
    person_block = False
    env = (0.0, 0.0, 0.0, 0.0)
    core = (0.0, 0.0, 0.0, 0.0)
    page = 0.0
    if has_person:
        page = now - inp[IN_PT]
        if page < 0.0:
            page = 0.0
        pv0 = inp[IN_PV0]
        pv1 = inp[IN_PV1]
        pvs = math.hypot(pv0, pv1)
        pmax = fp[P_PMAX]
        vp = pmax if pmax > pvs else pvs
        pstd = inp[IN_PSTD]
        sig = pstd if math.isfinite(pstd) and pstd > 0.0 else 0.0
        top0 = pp2 + fp[P_PHEAD] + fp[P_PABOVE]
        R0 = fp[P_RKO] + vp * page
        infl = fp[P_PSTDK] * sig
        pmargin = fp[P_PMARGIN]
        (has_env, e0, e1, e2, e3, has_core, k0, k1, k2, k3) = _person_limits(
            px, py, pz, vx, vy, vz, pp0, pp1, vp, R0, top0, infl, sig, pmargin, vmax, vzmax,
            fp)
        env = (e0, e1, e2, e3)
        core = (k0, k1, k2, k3)
        # (the core is only added where the envelope binds, before any escape plane)
        person_block = has_env
        if has_env:
            if nF > 0:
                ex, ey, ez, be = env
                axy = math.hypot(ex, ey)
                reach_xy = vmax * axy
                hi_z = vzmax
                for i in range(nF):
                    o = i * CON_W
                    nx, ny, nz, b = F[o], F[o + 1], F[o + 2], F[o + 3]
                    if nz == 0.0:
                        d = ex * nx + ey * ny
                        if vmax * d < b * axy and -vmax < b < vmax:
                            r = b * d + math.sqrt(vmax * vmax - b * b) * abs(ex * ny - ey * nx)
                            if r < reach_xy:
                                reach_xy = r
                    elif nz < 0.0 and -b < hi_z:
                        hi_z = -b
                if (reach_xy + ez * hi_z - be < fp[P_ESC_SLACK] and
                        (reach_xy < vmax * axy or (ez > 0.0 and hi_z < vzmax))):
                    changed, h_e, env2, h_c, core2 = _escape_plane(
                        env, core, has_core, F, nF, hs, pts, feas, px, py, pz, vx, vy, vz,
                        pp0, pp1, vp, R0 + infl, top0 + infl, pmargin, R0 + sig, top0 + sig,
                        vmax, vzmax, fp)
                    if changed:
                        has_env, env, has_core, core = h_e, env2, h_c, core2

    # assemble: separation, person envelope, fence, person core (projection order)
    nc = 0
    for i in range(nS):
        for c in range(CON_W):
            C[nc * CON_W + c] = Sb[i * CON_W + c]
        nc += 1
    if has_env:
        nc = _con(C, nc, env[0], env[1], env[2], env[3], K_PERSON, -1.0, page)
    for i in range(nF):
        for c in range(CON_W):
            C[nc * CON_W + c] = F[i * CON_W + c]
        nc += 1
    if person_block and has_core:
        nc = _con(C, nc, core[0], core[1], core[2], core[3], K_PERSON, -2.0, page)

    # --- accel shaping ball
    ex_, ey_ = ux - vx, uy - vy
    e = math.hypot(ex_, ey_)
    shaped = 0.0
    if e > rxy:
        k = rxy / e
        ux2, uy2 = vx + ex_ * k, vy + ey_ * k
        shaped += e - rxy
        ux, uy = ux2, uy2
    if uz - vz > rz_:
        shaped += uz - vz - rz_
        uz = vz + rz_
    elif vz - uz > rz_:
        shaped += vz - uz - rz_
        uz = vz - rz_
    if shaped > 0.0:
        n = _rec(out, n, K_ACCEL, shaped, 0.0, 0.0)
    ux, uy, uz = _speed_limits(ux, uy, uz, vmax, vzmax)

    if nc > 0:
        cut = False
        for i in range(nc):
            if _resid(C, i, ux, uy, uz) > 1e-12:
                cut = True
                break
        if cut:
            ux, uy, uz, n = _project(C, nc, amounts, sel, ux, uy, uz, vmax, vzmax, passes,
                                     out, n)

    hx2 = cy * ux + sy * uy
    hy2 = -sy * ux + cy * uy
    if not math.isfinite(hx2 + hy2 + uz + wr):
        return -1
    out[0] = hx2
    out[1] = hy2
    out[2] = uz
    out[3] = wr
    return _ids(fp, ip, out, n)


@njit(cache=True)
def _label_row(fp, lab, code, a, b):
    """The label table's row of (code, a, b) (exactly equal, the sign of a zero age too),
    inserted if new; -1 when this call has already filled every row."""
    cnt = int(fp[lab])
    for r in range(cnt):
        o = lab + LAB_HDR + 3 * r
        if fp[o] == code and fp[o + 1] == a and fp[o + 2] == b and \
                math.copysign(1.0, fp[o + 2]) == math.copysign(1.0, b):
            return r
    if fp[lab + 1] < 0.0:
        fp[lab + 1] = cnt  # the first row this call inserts
    if cnt == LAB_M:
        if fp[lab + 2] != 0.0:
            return -1  # (a second wrap within one call: more labels than rows)
        fp[lab + 2] = 1.0
        cnt = 0
    if fp[lab + 2] != 0.0 and cnt >= fp[lab + 1]:
        return -1  # wrapped onto a row inserted by this call
    o = lab + LAB_HDR + 3 * cnt
    fp[o] = code
    fp[o + 1] = a
    fp[o + 2] = b
    fp[lab] = cnt + 1
    return cnt


@njit(cache=True)
def _ids(fp, ip, out, n):
    """Rewrite the n records (code, amount, a, b) in place as (id, amount), the id's int64
    bits in the float64 slot (see ID_ALT). Returns n, plus RET_NEW_LABELS when the label
    table got new rows (fp[lab + 1] is the first), or RET_LABELS_OVERFLOW when this call
    has more labels than the table has rows (the caller then runs the Python filter)."""
    oi = out.view(np.int64)
    lab = ip[I_LAB]
    fp[lab + 1] = -1.0
    fp[lab + 2] = 0.0
    flags = 0
    for i in range(n):
        o = OUT_REC + REC_W * i
        code = int(out[o])
        amount = out[o + 1]
        if code == K_SEP or code == K_SEP_HARD or code == K_PERSON:
            r = _label_row(fp, lab, out[o], out[o + 2], out[o + 3])
            if r < 0:
                return n + RET_LABELS_OVERFLOW
            rid = ip[I_LAB_GID] + r
        else:
            if code == K_ALT:
                local = ID_ALT + int(out[o + 2])
            elif code == K_FENCE_SEG:
                local = ip[I_ID_SEG] + int(out[o + 2])
            elif code == K_FENCE_CIRC:
                local = ip[I_ID_CIRC] + int(out[o + 2])
            else:
                local = code
            rid = ip[ip[I_GMAP] + local]
        oi[OUT_REC + 2 * i] = rid
        out[OUT_REC + 2 * i + 1] = amount
    if fp[lab + 1] >= 0.0:
        flags = RET_NEW_LABELS
    return n + flags


@njit(cache=True)
def _project(C, nc, amounts, sel, ux, uy, uz, vmax, vzmax, passes, out, n):
    """The cyclic projection, the active-set guess, the exact fallback and the records of
    the limits that acted (filter(), from '--- cyclic projection' on)."""
    for i in range(nc):
        amounts[i] = 0.0
    u0x, u0y, u0z = ux, uy, uz
    moved = False
    for it in range(passes + 4):
        moved = False
        for i in range(nc):
            nx = C[i * CON_W + 0]
            ny = C[i * CON_W + 1]
            nz = C[i * CON_W + 2]
            viol = C[i * CON_W + 3] - (nx * ux + ny * uy + nz * uz)
            if viol > 1e-12:
                ux += viol * nx
                uy += viol * ny
                uz += viol * nz
                amounts[i] += viol
                moved = True
        if not moved:
            break
        if it == 1:
            # (allocated here, on the rare path only: a call that cuts costs no allocation)
            S = np.empty(3, dtype=np.int64)
            m = 0
            for i in range(nc):
                if amounts[i] > 0.0 and \
                        _resid(C, i, ux, uy, uz) > -1e-6:
                    sel[m] = i
                    m += 1
            if m > 3:
                # sorted(S, key=amounts, reverse=True)[:3]: largest first, ties in order
                for q in range(3):
                    best = -1
                    for r in range(m):
                        i = int(sel[r])
                        if i < 0:
                            continue
                        if best < 0 or amounts[i] > amounts[int(sel[best])]:
                            best = r
                    S[q] = int(sel[best])
                    sel[best] = -1.0
                m = 3
            else:
                for q in range(m):
                    S[q] = int(sel[q])
            ok, kx, ky, kz = _kkt(u0x, u0y, u0z, C, nc, S, m, vmax, vzmax, amounts)
            if ok:
                ux, uy, uz = kx, ky, kz
                moved = False
                break
        if it < passes:
            ux, uy, uz = _speed_limits(ux, uy, uz, vmax, vzmax)
    worst = 0.0
    if moved:
        for i in range(nc):
            viol = _resid(C, i, ux, uy, uz)
            if viol > worst:
                worst = viol
    if worst > 1e-6:
        ok, kx, ky, kz = _exact_projection(u0x, u0y, u0z, C, nc, amounts, vmax, vzmax)
        if ok:
            ux, uy, uz = kx, ky, kz
            worst = 0.0
    for i in range(nc):
        a = amounts[i]
        if a > 0.0:
            n = _rec(out, n, C[i * CON_W + 4], a, C[i * CON_W + 5], C[i * CON_W + 6])
    if worst > 1e-6:
        n = _rec(out, n, K_INFEASIBLE, worst, 0.0, 0.0)
    return ux, uy, uz, n
