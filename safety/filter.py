"""The safety filter: the policy's velocity command in, a safe command out.

How it keeps the vehicle safe (the argument the property tests check):

1. *Shaping.* The command is kept within ``accel x tau`` of the vehicle's current velocity
   (``SafetyConfig.shaping_radius_*``). A first-order velocity tracker then never hits its
   acceleration limit, and its stop point ``p_hat = p + lag v`` (``lag = tau - dt``, exact
   for the semi-implicit Euler model in aircap.task.dynamics) moves exactly with the
   command: ``p_hat[k+1] = p_hat[k] + T u[k]``. The vehicle's own position trails p_hat
   while it approaches anything, so keeping p_hat out of a keep-out keeps the vehicle out.
2. *Stopping-distance caps* (ArduPilot AC_Avoid's ``v <= sqrt(2 a d)``). For every nearby
   limit the clearance D of the stop point along the limit's normal n (from the vehicle's
   actual position, so a convex obstacle's curvature only helps) caps the closing speed:
   ``-n.u <= min(sqrt(2 b D), D / T)`` (the second term: no overshoot within one held
   tick). Inside the margin (D < 0) the same law pushes back out. Only the normal
   component is cut, so the vehicle slides along the limit.
3. *Teammates*: the same cap on the relative stop points, each drone taking
   ``reciprocal_share`` of it; an aged teammate state is extrapolated by its reported
   velocity and its keep-out inflated by ``(max speed + lag x max accel) x age``. Below
   the hard minimum separation the closing component is removed outright.
4. *Person*: a cylinder (radius, up to a height above the head), grown by the estimate's
   age x the person's worst-case speed, at which the person is assumed to close in. Two
   layers: an envelope (plus a margin and k x the estimate's sigma) that yields to the
   fence, and a core (plus 1 sigma) that yields to nothing.
   The keep-out's half-space is normally the one through the cylinder's nearest point
   (the most clearance). Any other plane separating the stop point from the cylinder
   keeps the vehicle out as well, and when the nearest one points through a fence or
   altitude limit (a drone pinned against the fence, the person walking at it) it leaves
   no command where sliding along the fence or climbing over the person would: then a
   few turned and tilted planes are scored against the fence's half-planes and the one
   with the most slack is used (``_escape_plane``), early enough that the vehicle starts
   sliding while it still can.
5. The caps are half-spaces on u; they are enforced by cyclic projection (POCS) after the
   speed limits and the shaping ball, with the half-spaces last, and solved exactly on
   the active limits when the projection stalls. Any input that is not finite gives a
   hold.
6. When no command meets every limit (the person, assumed to close at
   ``person_max_speed_m_s``, corners the drone against the fence faster than it can slide
   away), the priority is explicit: the person keep-out's core (the configured cylinder
   + 1 sigma + staleness) wins over everything, then the fence, then the keep-out's
   envelope (margin, k sigma), then separation. A person may be hurt by a drone; a fence
   margin crossed for a moment hurts no one, and the breach raises the failsafe
   (``fence_breach``, FailsafeInputs.fence_breached). The ``infeasible`` intervention
   reports every such tick.

Pure code: no I/O, no clock (``now`` is an argument). Two backends compute the same
thing. ``"python"`` (``_filter_python``, the reference) works on plain Python floats
(3-vectors were cheaper as floats than as numpy arrays at this size, measured by the
bench), with the heading<->world rotation written out inline (it is
aircap.core.frames.heading_to_world / world_to_heading; a test checks they agree).
``"compiled"``, the default, does the same arithmetic in a numba kernel
(aircap.safety.kernel) on arrays packed once at construction; the wrapper packs the
inputs (a malformed one goes to the Python filter, so the holds and ``invalid_count``
are the same), the kernel checks them as the Python filter does and returns each
intervention as a record id, which shared tables turn into the Intervention (in
straight-line code generated per record count, ``_reader``: in the bench's loop, building
and dropping these objects was the largest part of a call). The kernel is compiled, or
loaded from numba's cache, by the constructor's warm-up call, which is also checked
against the Python filter, so a control tick never compiles. Where numba is missing or
that fails, the filter logs a warning and runs the Python path.
tests/test_safety_kernel.py checks that the two backends agree (command, intervention
kinds, amounts, details, holds). One compiled filter reuses its buffers from call to call,
so don't call it from two threads at once.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import weakref
from collections.abc import Sequence
from itertools import combinations
from typing import NamedTuple

import numpy as np

from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.safety.config import SafetyConfig
from aircap.safety.fence import INCLUSION_CIRCLE_SIDES, Geofence, polygon_area
from aircap.safety.potential import potential

_sqrt = math.sqrt
_isfinite = math.isfinite
# Candidate keep-out planes when the nearest one opposes the fence (see _escape_plane):
# rotations about the vertical and tilts up, as (cos, sin).
_ROTATIONS = tuple((math.cos(s * math.radians(a)), math.sin(s * math.radians(a)))
                   for a in (20.0, 40.0, 60.0, 75.0) for s in (1.0, -1.0))
# Below this slack (m/s) of the nearest keep-out plane against the fence, other planes are
# tried: early enough that a pinned vehicle starts sliding while it still can (tests: the
# pinned-at-the-fence property and the seed 1 episode 8954 regression).
_ESCAPE_SLACK_M_S = 2.0
_TILTS = tuple((math.cos(math.radians(a)), math.sin(math.radians(a)))
               for a in (30.0, 60.0, 90.0))


class Intervention(NamedTuple):
    """One change the filter made: which limit (``kind``), by how much (``amount``: m/s for
    velocity limits, rad/s for yaw rate) and on what (``detail``).

    Immutable, equal and hashed by value, and equal only to another Intervention (as the
    frozen dataclass it was). A tuple underneath: the compiled filter builds a tick's
    records with ``tuple.__new__``, without NamedTuple's Python-level ``__new__`` (measured
    in the bench loop: the per-record object building was the largest part of a call's
    tail). Being a tuple, it also unpacks as ``kind, amount, detail``."""

    kind: str
    amount: float
    detail: str

    # (False, not NotImplemented, for another class: a plain tuple's reflected == would
    # compare the fields)
    def __eq__(self, other):
        return other.__class__ is Intervention and tuple.__eq__(self, other)

    def __ne__(self, other):
        return other.__class__ is not Intervention or tuple.__ne__(self, other)

    __hash__ = tuple.__hash__

    def _unordered(self, other):
        return NotImplemented

    # (no ordering, as the dataclass had none: a plain tuple's would compare field-wise)
    __lt__ = __le__ = __gt__ = __ge__ = _unordered


_new = object.__new__
_tuple_new = tuple.__new__


def _iv(kind: str, amount: float, detail: str) -> Intervention:
    """Intervention(kind, amount, detail) without NamedTuple's Python-level __new__."""
    return _tuple_new(Intervention, (kind, amount, detail))


# The compiled filters' record id -> kind and detail (the kernel returns (id, amount) per
# record, see aircap.safety.kernel.ID_ALT), shared by every filter in the process: each
# (kind, detail) whose detail is fixed (a speed limit, a fence segment, ...) has one id,
# whatever the filter, so these lists and strings stay in cache across the filters of a
# swarm or a bench; each filter also owns a block of LAB_M ids for its label table's rows
# (a teammate's or the person's detail carries the state's age), reused after the filter
# is collected. Bounded: distinct fixed details, plus a block per live filter.
_TABLE_KINDS: list = []
_TABLE_DETAILS: list = []
_TABLE_IDS: dict[tuple[str, str], int] = {}
_TABLE_FREE: list[int] = []  # blocks of collected filters
_TABLE_LOCK = threading.Lock()  # (filters may be built in several threads)


def _table_id(kind: str, detail: str) -> int:
    """The shared id of a fixed (kind, detail)."""
    with _TABLE_LOCK:
        i = _TABLE_IDS.get((kind, detail))
        if i is None:
            i = _TABLE_IDS[(kind, detail)] = len(_TABLE_KINDS)
            _TABLE_KINDS.append(kind)
            _TABLE_DETAILS.append(detail)
        return i


def _table_block(m: int) -> int:
    """The first of m consecutive ids for one filter's label rows (filled as it goes)."""
    with _TABLE_LOCK:
        if _TABLE_FREE:
            return _TABLE_FREE.pop()
        i = len(_TABLE_KINDS)
        _TABLE_KINDS.extend([None] * m)
        _TABLE_DETAILS.extend([None] * m)
        return i


def _speed_limits(ux: float, uy: float, uz: float, vmax: float, vzmax: float):
    """The horizontal and vertical speed limits on a command, without a record (the
    callers record them where they apply first); kernel._speed_limits is the same."""
    sp = math.hypot(ux, uy)
    if sp > vmax:
        ux *= vmax / sp
        uy *= vmax / sp
    if uz > vzmax:
        uz = vzmax
    elif uz < -vzmax:
        uz = -vzmax
    return ux, uy, uz


def _t_out(now) -> float:
    """The time stamp of the command returned for ``now``: 0.0 where it is no finite
    number."""
    return now if isinstance(now, (int, float)) and _isfinite(now) else 0.0


# Intervention kinds (documented, stable: logs and tests use them).
INVALID_INPUT = "invalid_input"
SPEED_XY = "speed_xy"
SPEED_Z = "speed_z"
YAW_RATE = "yaw_rate"
ACCEL = "accel_shaping"
POTENTIAL = "potential_field"
FENCE = "fence"
FENCE_BREACH = "fence_breach"
ALTITUDE = "altitude"
SEPARATION = "separation"
SEPARATION_HARD = "separation_hard"
PERSON = "person_keepout"
INFEASIBLE = "infeasible"
_D_BREACH = "outside the fence: no horizontal fence limits (failsafe)"
_D_ACCEL = "kept within accel x tau of the velocity"
_D_INFEASIBLE = "limits conflict; the person keep-out core, then the fence won"

# The compiled path's buffers are sized for this many teammates at first (grown on demand).
_TEAMMATES_PREALLOCATED = 8
# The call's input layout (aircap.safety.kernel's IN_*, TM_W; checked at set-up): the own
# state and command (12), IN_HAS_PERSON, the person (8, zeros without one), IN_NT; then
# TM_W numbers per teammate from IN_TM.
_IN_LAYOUT = (12, 13, 21, 22, 8)  # IN_HAS_PERSON, IN_PP0, IN_NT, IN_TM, TM_W
_PACK_OWN_PERSON = struct.Struct("22d").pack_into
_PACK_OWN = struct.Struct("13d64xd").pack_into
_PACK_TM = struct.Struct("8d").pack_into
_IN_TM_BYTES = 8 * 22
_TM_BYTES = 8 * 8
_UNPACK4 = struct.Struct("4d").unpack_from
# The kernel's label table rows read back (filter.SafetyFilter._labels): its header
# (count, first new row, wrapped) and a row (code, a, the bits of b, so that -0.0, which
# formats as "-0.00", is its own key).
_LABEL_HDR = struct.Struct("3d").unpack_from
_LABEL_ROW = struct.Struct("ddq").unpack_from
_F64 = struct.Struct("d").unpack_from
#: a label row's (code, a, bits of b) -> its (kind, detail), shared by all filters (a
#: swarm's filters see the same teammate and person ages); cleared when it holds
#: _LABEL_TEXT_MAX (in flight the ages rarely repeat)
_LABEL_TEXT: dict = {}
_LABEL_TEXT_MAX = 4096
#: n -> the reader of the kernel's command and n records (_reader)
_READERS: dict = {}


def _reader(n: int):
    """The function that reads the kernel's command and n records (id, amount) from
    ``out`` and returns (hx, hy, uz, wr, [n Interventions]): one struct unpack straight into
    locals and the list written out, one ``tuple.__new__`` per record (generated once per
    n, as collections.namedtuple writes its __new__). Why generated: measured in the bench
    loop (cold caches), a loop or comprehension over slices of the unpacked tuple costs
    more than these few straight-line bytecodes, and so did a C-level map/zip."""
    with _TABLE_LOCK:
        f = _READERS.get(n)
        if f is None:
            recs = ", ".join(f"i{k}, a{k}" for k in range(n))
            items = ", ".join(f"_new(_Iv, (_kind[i{k}], a{k}, _detail[i{k}]))"
                              for k in range(n))
            src = (f"def read(out):\n    hx, hy, uz, wr, {recs} = _unpack(out)\n"
                   f"    return hx, hy, uz, wr, [{items}]\n")
            ns = {"_unpack": struct.Struct("4d" + "qd" * n).unpack_from, "_new": _tuple_new,
                  "_Iv": Intervention, "_kind": _TABLE_KINDS, "_detail": _TABLE_DETAILS}
            exec(src, ns)  # (src is made of n and fixed names only)
            f = _READERS[n] = ns["read"]
        return f


_log = logging.getLogger(__name__)


def _cap(D: float, b2: float, T: float) -> float:
    """Largest allowed closing speed for stop-point clearance D (negative: must open):
    ``min(sqrt(b2 D), D / T)``, the stopping-distance law and no overshoot in one tick."""
    if D >= 0.0:
        return min(_sqrt(b2 * D), D / T)
    return -min(_sqrt(-b2 * D), -D / T)


def _kkt(u0, cons, S, vmax, vzmax):
    """Projection of u0 on the planes of the limits ``S`` (indices into cons, at most 3),
    if it is the projection on all of them: multipliers >= 0, every limit met, within the
    speed limits. Returns (u, amounts) (the multipliers, 0 off S) or None."""
    k = len(S)
    ux, uy, uz = u0
    if k == 1:
        nx, ny, nz, b = cons[S[0]][:4]
        lam = (b - (nx * ux + ny * uy + nz * uz),)
        N = ((nx, ny, nz),)
    elif k == 2:
        a = cons[S[0]]
        c = cons[S[1]]
        r0 = a[3] - (a[0] * ux + a[1] * uy + a[2] * uz)
        r1 = c[3] - (c[0] * ux + c[1] * uy + c[2] * uz)
        g12 = a[0] * c[0] + a[1] * c[1] + a[2] * c[2]  # unit normals: g11 = g22 = 1
        det = 1.0 - g12 * g12
        if det < 1e-12:
            return None
        lam = ((r0 - g12 * r1) / det, (r1 - g12 * r0) / det)
        N = (a, c)
    elif k == 3:
        a, c, e = cons[S[0]], cons[S[1]], cons[S[2]]
        r0 = a[3] - (a[0] * ux + a[1] * uy + a[2] * uz)
        r1 = c[3] - (c[0] * ux + c[1] * uy + c[2] * uz)
        r2 = e[3] - (e[0] * ux + e[1] * uy + e[2] * uz)
        b_ = a[0] * c[0] + a[1] * c[1] + a[2] * c[2]
        c_ = a[0] * e[0] + a[1] * e[1] + a[2] * e[2]
        f_ = c[0] * e[0] + c[1] * e[1] + c[2] * e[2]
        # G = [[1, b, c], [b, 1, f], [c, f, 1]]; Cramer's rule
        c1 = 1.0 - f_ * f_
        c2 = b_ - f_ * c_
        c3 = b_ * f_ - c_
        det = c1 - b_ * c2 + c_ * c3
        if abs(det) < 1e-12:
            return None
        lam = ((r0 * c1 - b_ * (r1 - f_ * r2) + c_ * (r1 * f_ - r2)) / det,
               ((r1 - f_ * r2) - r0 * c2 + c_ * (b_ * r2 - r1 * c_)) / det,
               ((r2 - r1 * f_) - b_ * (b_ * r2 - r1 * c_) + r0 * c3) / det)
        N = (a, c, e)
    else:
        return None
    for l_, n in zip(lam, N):
        if l_ < -1e-12:
            return None
        ux += l_ * n[0]
        uy += l_ * n[1]
        uz += l_ * n[2]
    if ux * ux + uy * uy > (vmax + 1e-9) ** 2 or abs(uz) > vzmax + 1e-9:
        return None
    for nx, ny, nz, b, _k, _l in cons:
        if b - (nx * ux + ny * uy + nz * uz) > 1e-9:
            return None
    amounts = [0.0] * len(cons)
    for l_, i in zip(lam, S):
        amounts[i] = l_
    return (ux, uy, uz), amounts


def _exact_projection(u0, cons, amounts, vmax, vzmax):
    """Nearest point to u0 satisfying every half-space in ``cons``: tries active sets of
    1, 2 and 3 of the (at most 4) limits that acted most, and returns the first that meets
    the KKT conditions (feasible, multipliers >= 0), which for this convex problem is the
    optimum. Returns (u, multipliers) or None when none does within the speed limits too.
    Small dense algebra by hand (Cramer's rule): numpy's per-call overhead is larger than
    the whole solve at this size."""
    acted = sorted((i for i in range(len(cons)) if amounts[i] > 0.0),
                   key=lambda i: -amounts[i])[:4]
    m = len(acted)
    N = [cons[i][:3] for i in acted]
    R = [cons[i][3] - (n[0] * u0[0] + n[1] * u0[1] + n[2] * u0[2]) for i, n in zip(acted, N)]
    G = [[a[0] * b[0] + a[1] * b[1] + a[2] * b[2] for b in N] for a in N]
    for k in (1, 2, 3):
        for S in combinations(range(m), k):
            if k == 1:
                lam = (R[S[0]],)  # unit normal
            elif k == 2:
                p, q = S
                g11, g12, g22 = G[p][p], G[p][q], G[q][q]
                det = g11 * g22 - g12 * g12
                if abs(det) < 1e-12:
                    continue
                lam = ((g22 * R[p] - g12 * R[q]) / det, (g11 * R[q] - g12 * R[p]) / det)
            else:
                p, q, t = S
                a_, b_, c_ = G[p][p], G[p][q], G[p][t]
                e_, f_, i_ = G[q][q], G[q][t], G[t][t]
                c1 = e_ * i_ - f_ * f_
                c2 = b_ * i_ - f_ * c_
                c3 = b_ * f_ - e_ * c_
                det = a_ * c1 - b_ * c2 + c_ * c3
                if abs(det) < 1e-12:
                    continue
                r0, r1, r2 = R[p], R[q], R[t]
                lam = ((r0 * c1 - b_ * (r1 * i_ - f_ * r2) + c_ * (r1 * f_ - e_ * r2)) / det,
                       (a_ * (r1 * i_ - f_ * r2) - r0 * c2 + c_ * (b_ * r2 - r1 * c_)) / det,
                       (a_ * (e_ * r2 - r1 * f_) - b_ * (b_ * r2 - r1 * c_) + r0 * c3) / det)
            if min(lam) < -1e-12:
                continue
            ux, uy, uz = u0
            for l_, j in zip(lam, S):
                n = N[j]
                ux += l_ * n[0]
                uy += l_ * n[1]
                uz += l_ * n[2]
            if ux * ux + uy * uy > (vmax + 1e-9) ** 2 or abs(uz) > vzmax + 1e-9:
                continue
            ok = True
            for nx, ny, nz, bb, _k, _l in cons:
                if bb - (nx * ux + ny * uy + nz * uz) > 1e-9:
                    ok = False
                    break
            if not ok:
                continue
            lams = [0.0] * len(cons)
            for l_, j in zip(lam, S):
                lams[acted[j]] = l_
            return (ux, uy, uz), lams
    return None


def _inside_parts(fence: Geofence):
    """What the exact inside test reads: exclusion circles (cx, cy, r^2), exclusion
    polygons' ray-casting edges (xi, yi, yj, dx, dy), the same for inclusions, and whether
    there is any inclusion region (the compiled filter packs the same numbers)."""

    def edges(poly):
        out = []
        n = len(poly)
        for i in range(n):
            xi, yi = poly[i]
            xj, yj = poly[i - 1]
            if yi != yj:
                out.append((xi, yi, yj, xj - xi, yj - yi))
        return tuple(out)

    return (tuple((cx, cy, r * r) for cx, cy, r in fence.exclusion_circles),
            tuple(edges(p) for p in fence.exclusion_polygons),
            tuple((cx, cy, r * r) for cx, cy, r in fence.inclusion_circles),
            tuple(edges(p) for p in fence.inclusion_polygons),
            fence.has_inclusion)


def _inside_test(fence: Geofence):
    """Geofence.contains_xy with the ray-casting edges precomputed (same arithmetic, a
    test checks they agree): the filter asks it near boundaries every tick."""
    exc_c, exc_p, inc_c, inc_p, has_inc = _inside_parts(fence)

    def crossings(x, y, es):
        inside = False
        for xi, yi, yj, dx, dy in es:
            if (yi > y) != (yj > y) and x < dx * (y - yi) / dy + xi:
                inside = not inside
        return inside

    def inside(x, y):
        for cx, cy, r2 in exc_c:
            if (x - cx) ** 2 + (y - cy) ** 2 < r2:
                return False
        for es in exc_p:
            if crossings(x, y, es):
                return False
        if not has_inc:
            return True
        for cx, cy, r2 in inc_c:
            if (x - cx) ** 2 + (y - cy) ** 2 <= r2:
                return True
        for es in inc_p:
            if crossings(x, y, es):
                return True
        return False

    return inside


class _Grid:
    """Broad phase for the fence: a uniform grid over the fence's neighbourhood whose cells
    list the boundary segments and exclusion circles that can bind there (within ``box`` of
    the cell), and say whether the whole cell is inside (1), outside (0) or mixed (-1)."""

    CELL_M = 4.0

    def __init__(self, fence: Geofence, segs, box: float):
        self.box = box
        pts = [(s[0], s[1]) for s in segs] + [(s[0] + s[2], s[1] + s[3]) for s in segs]
        pts += [(cx + sx * r, cy + sy * r) for cx, cy, r in fence.exclusion_circles
                for sx in (-1, 1) for sy in (-1, 1)]
        self.empty = (-1, (), ())
        # per cell, the indices into segs / fence.exclusion_circles (the compiled filter's
        # CSR arrays)
        self.cell_segs: list[list[int]] = []
        self.cell_circles: list[list[int]] = []
        if not pts:
            self.nx = self.ny = 0
            self.x0 = self.y0 = 0.0
            self.inv = 1.0
            self.cells = []
            return
        P = np.array(pts)
        lo = P.min(axis=0) - box - self.CELL_M
        hi = P.max(axis=0) + box + self.CELL_M
        h = self.CELL_M
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.inv = 1.0 / h
        self.nx = int(math.ceil((hi[0] - lo[0]) / h))
        self.ny = int(math.ceil((hi[1] - lo[1]) / h))
        gx = self.x0 + (np.arange(self.nx) + 0.5) * h
        gy = self.y0 + (np.arange(self.ny) + 0.5) * h
        cxy = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)  # (C, 2)
        half_diag = h * math.sqrt(0.5)
        nC = len(cxy)
        if segs:
            A = np.array([(s[0], s[1]) for s in segs])
            D = np.array([(s[2], s[3]) for s in segs])
            rel = cxy[:, None, :] - A[None]
            t = np.clip((rel * D[None]).sum(-1) / (D * D).sum(-1)[None], 0.0, 1.0)
            dseg = np.linalg.norm(rel - t[..., None] * D[None], axis=-1)  # (C, S)
        else:
            dseg = np.full((nC, 0), np.inf)
        circ = fence.exclusion_circles
        if circ:
            C = np.array(circ)
            dcir = np.abs(np.linalg.norm(cxy[:, None, :] - C[None, :, :2], axis=-1) - C[None, :, 2])
        else:
            dcir = np.full((nC, 0), np.inf)
        dmin = np.minimum(dseg.min(axis=1, initial=np.inf), dcir.min(axis=1, initial=np.inf))
        pts3 = np.concatenate([cxy, np.full((nC, 1), 0.5 * (fence.min_alt_m + fence.max_alt_m))],
                              axis=1)
        inside = fence.contains_batch(pts3)
        near_s = dseg <= box + half_diag
        near_c = dcir <= box + half_diag
        self.cells = []
        for k in range(nC):
            flag = (1 if inside[k] else 0) if dmin[k] > half_diag + 1e-6 else -1
            si = [int(i) for i in np.flatnonzero(near_s[k])]
            ci = [int(i) for i in np.flatnonzero(near_c[k])]
            ss = tuple(segs[i] for i in si)
            cc = tuple((i, *circ[i]) for i in ci)
            self.cells.append((flag, ss, cc))
            self.cell_segs.append(si)
            self.cell_circles.append(ci)
        self.outside = (0 if fence.has_inclusion else -1, (), ())

    def cell(self, x: float, y: float):
        fx = (x - self.x0) * self.inv
        fy = (y - self.y0) * self.inv
        if fx >= 0.0 and fy >= 0.0:
            i, j = int(fx), int(fy)
            if i < self.nx and j < self.ny:
                return self.cells[i * self.ny + j]
        return self.outside if self.nx else self.empty


def _entry_point(dispatcher):
    """The compiled function's own CPython wrapper (numba's CompileResult.entry_point),
    called without the dispatcher's per-call type dispatch. Measured (bench loop, cold
    caches): the dispatcher's typeof / overload lookup is most of a call's overhead, and
    the filter's argument always has the one signature compiled (an int64: the address of
    its kernel.make_buffer array). Falls back to the dispatcher itself where numba does
    not expose it."""
    try:
        (sig,) = dispatcher.signatures
        ep = dispatcher.overloads[sig].entry_point
    except Exception:  # (another numba version's internals: the dispatcher is correct)
        return dispatcher
    return ep if callable(ep) else dispatcher


class SafetyFilter:
    """Command in, safe command out (see the module docstring).

    ``filter`` never raises on bad input: non-finite values yield a hold with an
    ``invalid_input`` intervention (counted in ``invalid_count``).
    """

    # (slots: more than 30 instance attributes give each filter a dict of its own, which
    # every attribute and method lookup then searches; measured in the bench loop, where
    # each filter's objects are cold at its call, the slots made the call faster)
    __slots__ = ("cfg", "fence", "invalid_count", "backend", "_T", "_age_rate", "_alt_hi",
                 "_alt_lo", "_bmix2", "_box_fence", "_buf", "_bxy2", "_bz2", "_cap",
                 "_d_vxy", "_d_vz", "_d_yaw", "_excl_circles", "_fmax", "_fp", "_fpmv",
                 "_grid", "_gridk", "_hot", "_in_tm", "_inp", "_inside", "_ip", "_k",
                 "_kernel", "_lab", "_lab8", "_lab_gid", "_lab_kinds", "_lag", "_out",
                 "_reach", "_reach_fence", "_ret_flags", "_segs", "_tm_w", "_vbound",
                 "_vxybound", "_vzbound", "__weakref__")

    def __init__(self, cfg: SafetyConfig, fence: Geofence | None, backend: str = "compiled"):
        if not isinstance(cfg, SafetyConfig):
            raise ValueError("SafetyFilter needs a SafetyConfig")
        if fence is not None and not isinstance(fence, Geofence):
            raise ValueError("SafetyFilter fence must be a Geofence or None")
        if backend not in ("compiled", "python"):
            raise ValueError(f"SafetyFilter backend must be 'compiled' or 'python', not "
                             f"{backend!r}")
        self.cfg = cfg
        self.fence = fence
        self.invalid_count = 0
        c = cfg
        self._lag = c.lag_s
        self._T = c.tick_s
        self._bxy2 = 2.0 * c.brake_accel_xy_m_s2
        self._bz2 = 2.0 * c.brake_accel_z_m_s2
        self._bmix2 = 2.0 * min(c.brake_accel_xy_m_s2, c.brake_accel_z_m_s2)
        self._vbound = math.hypot(c.max_speed_xy_m_s, c.max_speed_z_m_s) \
            + c.potential_max_push_m_s
        self._age_rate = self._vbound + self._lag * c.max_accel_xy_m_s2
        # A limit whose stop-point clearance exceeds this cannot bind this tick.
        self._reach = c.reach_m + self._lag * self._vbound
        vxy = c.max_speed_xy_m_s + c.potential_max_push_m_s
        # A half-space n.u >= b with b below these cannot cut any command the filter makes.
        self._vzbound = -(c.max_speed_z_m_s + c.potential_max_push_m_s + 1e-6)
        self._vxybound = -(vxy + 1e-6)
        self._reach_fence = vxy * vxy / self._bxy2 + 1.0
        self._box_fence = self._reach_fence + self._lag * vxy
        # The numbers filter() needs, unpacked into locals at each call (same order there).
        self._k = (c.max_yaw_rate_rad_s, c.max_speed_xy_m_s, c.max_speed_z_m_s,
                   c.potential_enabled, c.potential_gain, c.potential_clamp,
                   c.potential_max_push_m_s / c.potential_clamp, c.teammate_max_age_s,
                   c.neighbour_d_thr_m, c.neighbour_d_inf_m, c.person_d_thr_m,
                   c.person_d_inf_m, c.altitude_margin_m, c.fence_margin_m,
                   c.reciprocal_share, c.min_separation_m, c.separation_margin_m,
                   c.person_max_speed_m_s, c.person_head_above_estimate_m,
                   c.keepout_height_above_head_m, c.keepout_radius_m, c.person_std_k,
                   c.person_margin_m, c.shaping_radius_xy_m_s, c.shaping_radius_z_m_s,
                   c.projection_passes, c.tick_s)
        self._alt_hi = fence.max_alt_m if fence is not None else math.inf
        self._alt_lo = fence.min_alt_m if fence is not None else -math.inf
        self._d_yaw = f"limit {c.max_yaw_rate_rad_s} rad/s"
        self._d_vxy = f"limit {c.max_speed_xy_m_s} m/s"
        self._d_vz = f"limit {c.max_speed_z_m_s} m/s"
        segs = []
        if fence is not None:
            # Orientation of each segment's parent polygon, for the safe-side normal used
            # when the vehicle sits exactly on a segment.
            orient = {}
            for k, p in enumerate(fence.inclusion_polygons):
                orient[f"inclusion polygon {k}"] = (polygon_area(p) > 0, True)
            for k, _ in enumerate(fence.inclusion_circles):
                orient[f"inclusion circle {k}"] = (True, True)
            for k, p in enumerate(fence.exclusion_polygons):
                orient[f"exclusion polygon {k}"] = (polygon_area(p) > 0, False)
            for s in fence.segments:
                dx, dy = s.bx - s.ax, s.by - s.ay
                L = math.hypot(dx, dy)
                ccw, inclusion = orient[s.label.rsplit(" edge ", 1)[0]]
                # Left of a CCW inclusion edge is inside; right of a CCW exclusion edge is
                # outside (safe).
                left = ccw == inclusion
                nx0, ny0 = (-dy / L, dx / L) if left else (dy / L, -dx / L)
                # Chords of an inclusion circle's inscribed polygon: a vehicle between the
                # chord and the arc (within the sagitta) is inside the fence but on the
                # chord's unsafe side; there the chord's distance is taken as negative.
                parent = s.label.rsplit(" edge ", 1)[0]
                if parent.startswith("inclusion circle"):
                    r = fence.inclusion_circles[int(parent.split()[-1])][2]
                    flip = r * (1.0 - math.cos(math.pi / INCLUSION_CIRCLE_SIDES)) + 1e-6
                else:
                    flip = -1.0
                segs.append((s.ax, s.ay, dx, dy, 1.0 / (L * L), flip, nx0, ny0, s.label))
        self._segs = tuple(segs)
        self._excl_circles = tuple(fence.exclusion_circles) if fence is not None else ()
        self._grid = _Grid(fence, self._segs, self._box_fence + c.fence_margin_m) \
            if fence is not None else None
        self._inside = _inside_test(fence) if fence is not None else None
        g = self._grid
        self._gridk = (g.x0, g.y0, g.inv, g.nx, g.ny, g.cells,
                       g.outside if g.nx else g.empty) if g is not None else None
        #: "compiled" (aircap.safety.kernel) or "python" (this module's reference code):
        #: what filter() runs; "python" also where the compiled filter could not be set up.
        self.backend = "python"
        self._kernel = None
        #: what filter() reads each call, in one attribute (kernel, buffer, inp, out,
        #: teammate capacity): None on the Python path
        self._hot = None
        if backend == "compiled":
            self._setup_compiled()

    # ------------------------------------------------------------ the compiled path
    def _setup_compiled(self) -> None:
        """Pack the kernel's arrays and warm it up with one call here, so that its compile
        (or its load from numba's cache, next to the sources) happens at construction,
        never in a control tick. The warm-up call is checked against the Python filter.
        Any failure (numba missing, a compile error, a mismatch) leaves the Python path in
        charge with a logged warning: construction does not fail for it."""
        try:
            from aircap.safety import kernel as K

            fence = self.fence
            extra = (self._lag, self._bxy2, self._bz2, self._bmix2, self._vbound,
                     self._age_rate, self._reach, self._vzbound, self._vxybound,
                     self._reach_fence, self._alt_hi, self._alt_lo)
            parts = _inside_parts(fence) if fence is not None else ((), (), (), (), False)
            self._fp, self._ip = K.pack_params(self._k, extra, _ESCAPE_SLACK_M_S, _ROTATIONS,
                                               _TILTS, self._grid, self._segs, fence, parts)
            self._fmax = int(self._ip[K.I_FMAX])
            if (K.IN_HAS_PERSON, K.IN_PP0, K.IN_NT, K.IN_TM, K.TM_W) != _IN_LAYOUT or \
                    K.IN_PT != K.IN_NT - 1:
                raise RuntimeError("the kernel's input layout is not the one filter() packs")
            self._in_tm, self._tm_w = K.IN_TM, K.TM_W
            self._cap = -1
            self._grow(_TEAMMATES_PREALLOCATED)
            # The kernel returns each record as (id, amount): the Intervention is
            # (kinds[id], amount, details[id]) (ids: kernel.ID_ALT). Every detail the fence
            # and the speed limits can give is known here; a teammate's or the person's
            # (with the state's age) is formatted when the kernel's label table first
            # holds it (_labels).
            n_lab = int(self._ip[K.I_ID_LAB])
            gmap = self._ip[int(self._ip[K.I_GMAP]):int(self._ip[K.I_GMAP]) + n_lab]
            for code, kind, detail in (
                    (K.K_YAW, YAW_RATE, self._d_yaw), (K.K_VXY, SPEED_XY, self._d_vxy),
                    (K.K_VZ, SPEED_Z, self._d_vz), (K.K_POT, POTENTIAL, "repulsive push"),
                    (K.K_BREACH, FENCE_BREACH, _D_BREACH), (K.K_ACCEL, ACCEL, _D_ACCEL),
                    (K.K_INFEASIBLE, INFEASIBLE, _D_INFEASIBLE),
                    (K.ID_ALT, ALTITUDE, "max altitude"),
                    (K.ID_ALT + 1, ALTITUDE, "min altitude")):
                gmap[code] = _table_id(kind, detail)
            for i, sg in enumerate(self._segs):
                gmap[K.ID_SEG + i] = _table_id(FENCE, sg[8])
            i0 = int(self._ip[K.I_ID_CIRC])
            for k in range(len(self._excl_circles)):
                gmap[i0 + k] = _table_id(FENCE, f"exclusion circle {k}")
            # this filter's own rows for the labels (released when it is collected)
            self._lab_gid = _table_block(K.LAB_M)
            self._ip[K.I_LAB_GID] = self._lab_gid
            weakref.finalize(self, _TABLE_FREE.append, self._lab_gid)
            self._lab = int(self._ip[K.I_LAB])
            self._lab8 = 8 * self._lab  # (its byte offset in fp)
            self._lab_kinds = {float(K.K_SEP): SEPARATION, float(K.K_SEP_HARD): SEPARATION_HARD,
                               float(K.K_PERSON): PERSON}
            self._ret_flags = (K.RET_NEW_LABELS, K.RET_LABELS_OVERFLOW, K.LAB_M, K.LAB_HDR)
            self._kernel = K.filter_kernel
            self._set_hot()
            self._warm_up()  # compiles, or loads from the cache, and checks one call
            self._kernel = _entry_point(K.filter_kernel)
            self._set_hot()
        except Exception as e:  # never fail a flight's start-up for the fast path
            self._kernel = None
            self._hot = None
            self.backend = "python"
            _log.warning("SafetyFilter: compiled filter unavailable (%s: %s); using the "
                         "Python filter", type(e).__name__, e)
            return
        self.backend = "compiled"

    def _grow(self, nt: int) -> None:
        """(Re)allocate the call's buffers for ``nt`` teammates (doubling): sized by the
        largest swarm seen, so a bigger one costs one reallocation, not a fallback."""
        from aircap.safety.kernel import buffer_views, make_buffer, out_size

        cap = max(nt, 2 * self._cap)
        # (fp and ip copied as they are: fp's label table is state the id tables follow)
        self._buf = make_buffer(self._fp, self._ip, self._in_tm + self._tm_w * cap,
                                out_size(self._fmax, cap))
        self._fp, self._ip, self._inp, self._out = buffer_views(self._buf)
        self._fpmv = memoryview(self._fp)  # (read by _labels)
        self._cap = cap
        self._set_hot()

    def _set_hot(self) -> None:
        # (the kernel takes the buffer's address: self._buf keeps it alive, and _grow
        # makes a new tuple with the new buffer's; the inputs are packed into, and the
        # results unpacked from, memoryviews of its parts: struct reads a memoryview's
        # buffer with less work than an ndarray's)
        self._hot = (self._kernel, self._buf.ctypes.data, memoryview(self._inp),
                     memoryview(self._out), self._cap) if self._kernel is not None else None

    def _warm_up(self) -> None:
        fence = self.fence
        lo, hi = (fence.min_alt_m, fence.max_alt_m) if fence is not None else (0.0, 10.0)
        z = 0.5 * (lo + hi) if math.isfinite(lo + hi) else 5.0
        own = DroneState(0.0, 0, (0.0, 0.0, z), (0.5, 0.0, 0.0), 0.1)
        mates = [(DroneState(0.0, 1, (1.5, 0.5, z), (0.0, 0.0, 0.0), 0.0), 0.1)]
        person = PersonEstimate(0.0, (3.0, 0.0, z - 1.0), (0.5, 0.0, 0.0), 0.0, 0.2)
        cmd = VelocityCommand(0.0, (9.0, 1.0, 3.0), 2.0)
        a, ia = self.filter(0.1, own, cmd, mates, person)
        b, ib = self._filter_python(0.1, own, cmd, mates, person)
        self.invalid_count = 0
        va = (*a.velocity_heading_m_s, a.yaw_rate_rad_s)
        vb = (*b.velocity_heading_m_s, b.yaw_rate_rad_s)
        if any(abs(x - y) > 1e-9 for x, y in zip(va, vb)) or \
                [i.kind for i in ia] != [i.kind for i in ib]:
            raise RuntimeError(f"the compiled filter's warm-up call disagrees with the Python "
                               f"filter: {a} {ia} != {b} {ib}")

    def _labels(self, n: int) -> int:
        """After a kernel call that returned flags with its record count ``n``: put the
        (kind, detail) of the labels the kernel's table got this call (RET_NEW_LABELS),
        formatted as _filter_python formats them, into the id tables; or, where the call
        had more labels than the table has rows (RET_LABELS_OVERFLOW), clear the table and
        return -2 (the caller runs the Python filter). Returns the record count. (The
        table read with struct from a memoryview and the texts shared in _LABEL_TEXT:
        measured in the bench loop, interleaved, a call with new labels took 14 us median
        with numpy slices and a format per row, 9 us so.)"""
        new, overflow, m, hdr = self._ret_flags
        if n >= overflow:
            self._fp[self._lab] = 0.0
            return -2
        fmv, lab8 = self._fpmv, self._lab8
        cnt, lo, wrapped = _LABEL_HDR(fmv, lab8)
        cnt, lo = int(cnt), int(lo)
        rows = [*range(lo, m), *range(cnt)] if wrapped else range(lo, cnt)
        base = self._lab_gid
        o = lab8 + 8 * hdr
        for r in rows:
            key = _LABEL_ROW(fmv, o + 24 * r)
            kd = _LABEL_TEXT.get(key)
            if kd is None:
                kd = self._label_text(key, _F64(fmv, o + 24 * r + 16)[0])
            _TABLE_KINDS[base + r], _TABLE_DETAILS[base + r] = kd
        return n - new

    def _label_text(self, key, b: float) -> tuple[str, str]:
        """The (kind, detail) of a label row (code, a, the bits of b) whose b is ``b``, as
        _filter_python formats it; kept in _LABEL_TEXT."""
        code, a, _bits = key
        kind = self._lab_kinds[code]
        kd = (kind, f"person {'envelope' if a == -1.0 else 'core'} (age {b:.2f} s)"
              if kind is PERSON else f"teammate {int(a)} (age {b:.2f} s)")
        if len(_LABEL_TEXT) >= _LABEL_TEXT_MAX:
            _LABEL_TEXT.clear()
        _LABEL_TEXT[key] = kd
        return kd

    def filter(self, now: float, own: DroneState, cmd: VelocityCommand,
               teammates: Sequence[tuple[DroneState, float]],
               person: PersonEstimate | None) -> tuple[VelocityCommand, list[Intervention]]:
        """Return the safe command (heading frame, like ``cmd``) and the interventions.

        The input checks are _filter_python's (the same holds and ``invalid_count``): its
        sums here, which raise on a non-number (a malformed input goes to _filter_python
        itself), their finiteness and the own state's plausibility in the kernel, which
        runs the arithmetic (aircap.safety.kernel)."""
        hot = self._hot
        if hot is None:
            return self._filter_python(now, own, cmd, teammates, person)
        kernel, addr, inp, out, cap = hot
        try:
            # Every attribute and value _filter_python reads, read and packed here; the
            # sums are its checks' sums: they raise where it raises (a non-number), and the
            # kernel checks that they are finite (and the own state plausible) itself.
            px, py, pz = own.position_enu_m
            vx, vy, vz = own.velocity_enu_m_s
            yaw = own.yaw_rad
            hx, hy, hz = cmd.velocity_heading_m_s
            wr = cmd.yaw_rate_rad_s
            _ = now + px + py + pz + vx + vy + vz + yaw + hx + hy + hz + wr
            own_id = own.drone_id
            oint = own_id.__class__ is int
            nt = 0
            o = _IN_TM_BYTES
            # (3-vectors unpacked: a longer one, which the Python filter takes, goes to it)
            for s, a in teammates:  # each into the kernel's input (IN_TM + TM_W j)
                t0, t1, t2 = s.position_enu_m
                w0, w1, w2 = s.velocity_enu_m_s
                ta = float(a)
                tid = s.drone_id
                _ = t0 + t1 + t2 + w0 + w1 + w2 + ta
                # the coincident split's side (by drone id, else by index)
                first = own_id > tid if oint and tid.__class__ is int else nt % 2 == 0
                if nt < cap:
                    _PACK_TM(inp, o, t0, t1, t2, w0, w1, w2, ta, 1.0 if first else 0.0)
                nt += 1
                o += _TM_BYTES
            if person is not None:
                p0, p1, p2 = person.position_enu_m
                q0, q1, q2 = person.velocity_enu_m_s
                pstd = person.position_std_m
                pt = person.t_s
                _ = p0 + p1 + p2 + q0 + q1 + q2 + pt
        except (TypeError, ValueError, AttributeError, IndexError, OverflowError,
                struct.error):
            # Malformed: the Python filter's own checks decide the hold (it stops at the
            # first non-finite value, so a malformed teammate after one may not count).
            return self._filter_python(now, own, cmd, teammates, person)
        if nt > cap:  # a bigger swarm than seen so far: grow, then pack again
            self._grow(nt)
            return self.filter(now, own, cmd, teammates, person)
        try:
            # the own state, the command, the person (IN_HAS_PERSON ... IN_PT) and NT
            if person is not None:
                _PACK_OWN_PERSON(inp, 0, now, px, py, pz, vx, vy, vz, yaw, hx, hy, hz, wr,
                                 1.0, p0, p1, p2, q0, q1, q2, pstd, pt, nt)
            else:
                _PACK_OWN(inp, 0, now, px, py, pz, vx, vy, vz, yaw, hx, hy, hz, wr, 0.0, nt)
        except (TypeError, ValueError, OverflowError, struct.error):
            # (a non-number position_std_m, where _filter_python raises)
            return self._hold(_t_out(now), "malformed input")
        n = kernel(addr)
        t_out = now if now.__class__ is float else _t_out(now)
        if n > 0:
            if n > 0xFFFF:  # (flags: new labels to format, or too many for the table)
                n = self._labels(n)
                if n < 0:
                    return self._filter_python(now, own, cmd, teammates, person)
            # the command and the n records (id, amount), the Interventions built from the
            # shared tables (see _reader)
            hx, hy, uz, wr, ivs = (_READERS.get(n) or _reader(n))(out)
        elif n == 0:
            hx, hy, uz, wr = _UNPACK4(out)
            ivs = []
        elif n == -1:  # absurd (finite but huge) inputs overflowed
            return self._hold(t_out, "input values out of range")
        else:  # (kernel.RET_INVALID)
            return self._hold(_t_out(now), "non-finite input (own state, command, teammate or "
                                     "person)")
        o = _new(VelocityCommand)  # skips the frozen __init__'s __setattr__ per field
        d = o.__dict__
        d["t_s"] = t_out
        d["velocity_heading_m_s"] = (hx, hy, uz)
        d["yaw_rate_rad_s"] = wr
        return o, ivs

    # ------------------------------------------------------------------ helpers
    def _hold(self, t: float, why: str) -> tuple[VelocityCommand, list[Intervention]]:
        self.invalid_count += 1
        return (VelocityCommand(t, (0.0, 0.0, 0.0), 0.0),
                [_iv(INVALID_INPUT, 0.0, why)])

    def _person_limits(self, px, py, pz, vx, vy, vz, pp, vp, R0, top0, infl, sig, margin,
                       vmax, vzmax):
        """(envelope, core): the keep-out cylinder's limits (nx, ny, nz, bound) for a person
        who may close at ``vp``, on the plane through the cylinder's nearest point. The
        envelope is the cylinder grown by ``infl`` with ``margin``, the core grown by
        ``sig``; None where a layer cannot bind this tick (the core is only looked at when
        the envelope binds)."""
        hxr, hyr = px - pp[0], py - pp[1]
        rh = math.hypot(hxr, hyr)
        if rh > 1e-9:
            ex, ey = hxr / rh, hyr / rh
        else:
            ex, ey = 1.0, 0.0
        lag, T = self._lag, self._T
        far = self._reach + self._vbound
        vbn = -self._vbound
        env = None
        for R, top, m in ((R0 + infl, top0 + infl, margin), (R0 + sig, top0 + sig, 0.0)):
            # Signed distance to the cylinder and the direction that leaves it soonest.
            if pz > top and rh <= R:
                nx, ny, nz, rho = 0.0, 0.0, 1.0, pz - top
            elif pz > top:
                a, bb = rh - R, pz - top
                rho = math.hypot(a, bb)
                nx, ny, nz = ex * a / rho, ey * a / rho, bb / rho
            elif rh < R and top - pz < R - rh:
                nx, ny, nz, rho = 0.0, 0.0, 1.0, pz - top  # inside, nearer the top
            else:
                nx, ny, nz, rho = ex, ey, 0.0, rh - R
            nxy = math.hypot(nx, ny)
            D = rho + lag * (nx * vx + ny * vy + nz * vz - vp * nxy) - m
            lim = None
            if D < far:
                b2 = self._bxy2 if nz * nz < 1e-6 else (self._bz2 if nxy < 1e-3 else
                                                          self._bmix2)
                b = min(-_cap(D, b2, T) + vp * nxy, vmax * nxy + vzmax * abs(nz))
                if b > vbn:
                    lim = (nx, ny, nz, b)
            if env is None:
                if lim is None:
                    return None, None
                env = lim
            else:
                return env, lim
        return env, None  # not reached

    def _escape_plane(self, env, core, cons, px, py, pz, vx, vy, vz, pp, vp, R_env, top_env,
                      margin, R_core, top_core, vmax, vzmax):
        """The keep-out plane when the nearest-point one opposes a fence limit (a drone
        pinned against the fence or under the ceiling with the person walking at it).

        Any plane that separates the stop point from the (grown) cylinder keeps the
        vehicle out: on the plane of unit normal n (nz >= 0) the cylinder's support
        function h(n) = n_xy.c + R |n_xy| + nz top gives the clearance n.p - h(n), which
        for the nearest-point normal is the distance _person_limits uses and for any other
        normal is smaller; the same stopping-distance law on it keeps the stop point on
        the plane's free side. The nearest plane is only the one with the most clearance,
        and when its normal points through the fence it leaves no command (the
        half-spaces are anti-parallel) while sliding along the fence, or climbing over
        the person, would. So a few candidate normals are tried (the nominal one rotated
        about the vertical by +-20..75 deg and tilted up by 30..90 deg), each scored by
        its slack: the most n.u any command within the speed limits and the fence and
        altitude limits can reach, minus the plane's bound. The core's slack counts
        first (lexicographically), then the envelope's. Candidates on which the stop
        point is already inside the core are refused (no guarantee there). The LP over
        the disk and the fence half-planes is solved exactly by enumerating its vertices
        (line-line and line-circle points, plus the disk's own maximiser): with at most
        ~5 half-planes a closed form is cheaper than any general solver's call overhead
        (scipy.optimize.linprog with HiGHS: 2.7 ms of CPU a call here, measured under
        load; this whole search takes ~16 us). Returns (env, core) limits as
        _person_limits does."""
        hs = []
        hi_z = vzmax
        for nx, ny, nz, b, kind, _l in cons:
            if kind is FENCE:
                hs.append((nx, ny, b))
            elif kind is ALTITUDE and nz < 0.0 and -b < hi_z:
                hi_z = -b  # max altitude: u_z <= -b
        V = vmax
        V2 = V * V * (1.0 + 1e-9)
        pts = []
        for i, (ax, ay, ab) in enumerate(hs):
            if -V < ab < V:  # the line meets the speed circle
                r = _sqrt(V * V - ab * ab)
                pts.append((ab * ax - r * ay, ab * ay + r * ax))
                pts.append((ab * ax + r * ay, ab * ay - r * ax))
            for cx, cy, cb in hs[i + 1:]:
                det = ax * cy - ay * cx
                if det > 1e-12 or det < -1e-12:
                    x = (ab * cy - cb * ay) / det
                    y = (ax * cb - ab * cx) / det
                    if x * x + y * y <= V2:
                        pts.append((x, y))
        feas = []
        for x, y in pts:
            for nx, ny, b in hs:
                if nx * x + ny * y < b - 1e-9:
                    break
            else:
                feas.append((x, y))
        if not feas:
            # No vertex: either no line cuts the disk (the whole disk is free) or the fence
            # limits alone conflict (leave that to the solver).
            for _hx, _hy, b in hs:
                if b > -V:
                    return env, core

        n0 = core[:3] if core is not None else env[:3]
        ex, ey = n0[0], n0[1]
        exy = math.hypot(ex, ey)
        if exy > 1e-9:
            ex, ey = ex / exy, ey / exy
        else:  # above the top: the horizontal direction away from the person's axis
            ex, ey = px - pp[0], py - pp[1]
            exy = math.hypot(ex, ey)
            ex, ey = (ex / exy, ey / exy) if exy > 1e-9 else (1.0, 0.0)
        # (nx, ny, nz, |n_xy|), the nominal first (it wins ties)
        cands = [(n0[0], n0[1], n0[2], math.hypot(n0[0], n0[1]))]
        for ca, sa in _ROTATIONS:
            cands.append((ca * ex - sa * ey, sa * ex + ca * ey, 0.0, 1.0))
        for ce, se in _TILTS:
            cands.append((ce * ex, ce * ey, se, ce))
        dxp, dyp = px - pp[0], py - pp[1]
        dzc, dze = pz - top_core, pz - top_env
        lag, T = self._lag, self._T
        bxy2, bz2, bmix2 = self._bxy2, self._bz2, self._bmix2
        best = None
        best_c = best_e = -math.inf
        D0 = None
        for n in cands:
            nx, ny, nz, nxy = n
            base = nx * dxp + ny * dyp
            w = lag * (nx * vx + ny * vy + nz * vz - vp * nxy)
            Dc = base - R_core * nxy + nz * dzc + w
            if D0 is None:
                D0 = Dc
            elif Dc < 0.0 and Dc < D0:
                continue  # this plane does not separate the stop point from the core
            # the most n.u the limits allow (the disk's maximiser if the fence lets it be)
            r = -math.inf
            if nxy > 1e-12:
                k = V / nxy
                ux, uy = nx * k, ny * k
                for hx, hy, b in hs:
                    if hx * ux + hy * uy < b - 1e-9:
                        break
                else:
                    r = V * nxy
            if r == -math.inf:
                if feas:
                    for x, y in feas:
                        t = nx * x + ny * y
                        if t > r:
                            r = t
                else:
                    r = 0.0  # nxy = 0 and no fence half-plane
            r += nz * hi_z
            b2 = bxy2 if nz * nz < 1e-6 else (bz2 if nxy < 1e-3 else bmix2)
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
            se = r - be
            if sc > best_c or se > best_e:
                best_c, best_e, best, b_env, b_core = sc, se, n, be, bc
        if best is cands[0] or best is None:
            return env, core
        nx, ny, nz, _nxy = best
        vb = -self._vbound
        return ((nx, ny, nz, b_env) if b_env > vb else None,
                (nx, ny, nz, b_core) if b_core > vb else None)

    def fence_breached(self, pos) -> bool:
        return self.fence is not None and not self.fence.contains(pos)

    # ------------------------------------------------------------------ the filter
    def _filter_python(self, now: float, own: DroneState, cmd: VelocityCommand,
                       teammates: Sequence[tuple[DroneState, float]],
                       person: PersonEstimate | None
                       ) -> tuple[VelocityCommand, list[Intervention]]:
        """filter() in plain Python: the reference (``backend="python"``)."""
        t_out = now if isinstance(now, (int, float)) and _isfinite(now) else 0.0
        try:
            px, py, pz = own.position_enu_m
            vx, vy, vz = own.velocity_enu_m_s
            yaw = own.yaw_rad
            hx, hy, hz = cmd.velocity_heading_m_s
            wr = cmd.yaw_rate_rad_s
            tm = [(s.position_enu_m, s.velocity_enu_m_s, float(a), s.drone_id)
                  for s, a in teammates]
            own_id = own.drone_id
            if person is not None:
                pp, pv, pstd, pt = (person.position_enu_m, person.velocity_enu_m_s,
                                    person.position_std_m, person.t_s)
            # One isfinite over a sum: NaN/inf anywhere makes the sum non-finite (finite
            # values so large that they overflow are refused too, harmlessly).
            ok = _isfinite(now + px + py + pz + vx + vy + vz + yaw + hx + hy + hz + wr)
            for tp, tv, ta, _id in tm:
                ok = ok and _isfinite(tp[0] + tp[1] + tp[2] + tv[0] + tv[1] + tv[2] + ta)
            if person is not None:
                ok = ok and _isfinite(pp[0] + pp[1] + pp[2] + pv[0] + pv[1] + pv[2] + pt)
            # plausibility: a local frame within 1000 km, vehicle speeds below 100 m/s
            ok = ok and -1e6 < px < 1e6 and -1e6 < py < 1e6 and -1e6 < pz < 1e6 and \
                vx * vx + vy * vy + vz * vz < 1e4
        except (TypeError, ValueError, AttributeError, IndexError):
            return self._hold(t_out, "malformed input")
        if not ok:
            return self._hold(t_out, "non-finite input (own state, command, teammate or "
                                     "person)")
        # The config's numbers as locals: one tuple unpack instead of an attribute lookup
        # each (measured: the lookups were a tenth of the cost of a typical call).
        (wmax, vmax, vzmax, pot_on, gain, clamp, push, tmax_age, nthr, ninf, pthr, pinf,
         alt_m, fence_m, share, dmin, sep_m, pmax, phead, pabove, rko, pstdk, pmargin, rxy,
         rz_, passes, T) = self._k

        out: list[Intervention] = []
        cy, sy = math.cos(yaw), math.sin(yaw)
        ux = cy * hx - sy * hy
        uy = sy * hx + cy * hy
        uz = hz

        # --- yaw rate and speed limits -------------------------------------------
        if wr > wmax or wr < -wmax:
            w2 = wmax if wr > 0 else -wmax
            out.append(_iv(YAW_RATE, abs(wr - w2), self._d_yaw))
            wr = w2
        sp = math.hypot(ux, uy)
        if sp > vmax:
            k = vmax / sp
            ux *= k
            uy *= k
            out.append(_iv(SPEED_XY, sp - vmax, self._d_vxy))
        if uz > vzmax or uz < -vzmax:
            z2 = vzmax if uz > 0 else -vzmax
            out.append(_iv(SPEED_Z, abs(uz - z2), self._d_vz))
            uz = z2

        # --- soft push: the reference's potential field --------------------------
        if pot_on:
            fx = fy = fz = 0.0
            for tp, tv, ta, _id in tm:
                a_ = ta if 0.0 < ta < tmax_age else (0.0 if ta <= 0.0 else tmax_age)
                dx = px - tp[0] - tv[0] * a_
                dy = py - tp[1] - tv[1] * a_
                dz = pz - tp[2] - tv[2] * a_
                d = _sqrt(dx * dx + dy * dy + dz * dz)
                if d < nthr and d > 1e-9:
                    f = potential(d, nthr, ninf, gain, clamp) * (push / d)
                    fx += f * dx
                    fy += f * dy
                    fz += f * dz
            if person is not None:
                dx, dy, dz = px - pp[0], py - pp[1], pz - pp[2]
                d = _sqrt(dx * dx + dy * dy + dz * dz)
                if d < pthr and d > 1e-9:
                    f = potential(d, pthr, pinf, gain, clamp) * (push / d)
                    fx += f * dx
                    fy += f * dy
                    fz += f * dz
            if fx or fy or fz:
                ux += fx
                uy += fy
                uz += fz
                out.append(_iv(POTENTIAL, _sqrt(fx * fx + fy * fy + fz * fz),
                               "repulsive push"))

        # --- constraints: n.u >= bound (n unit, away from the limit) ---------------
        lag = self._lag
        cons: list[tuple[float, float, float, float, str, str]] = []
        vb = -self._vbound
        bxy2 = self._bxy2
        cap = _cap

        fence = self.fence
        if fence is not None:
            qz = pz + lag * vz  # stop point height
            bz2 = self._bz2
            vzb = self._vzbound
            # (the stopping-distance cap written out: this runs every tick)
            D = self._alt_hi - qz - alt_m
            if D >= 0.0:
                s_, t_ = _sqrt(bz2 * D), D / T
                b = -(t_ if t_ < s_ else s_)
            else:
                s_, t_ = _sqrt(-bz2 * D), -D / T
                b = t_ if t_ < s_ else s_
            if b > vzmax:
                b = vzmax  # pushing back is limited to the climb rate
            if b > vzb:
                cons.append((0.0, 0.0, -1.0, b, ALTITUDE, "max altitude"))
            D = qz - self._alt_lo - alt_m
            if D >= 0.0:
                s_, t_ = _sqrt(bz2 * D), D / T
                b = -(t_ if t_ < s_ else s_)
            else:
                s_, t_ = _sqrt(-bz2 * D), -D / T
                b = t_ if t_ < s_ else s_
            if b > vzmax:
                b = vzmax
            if b > vzb:
                cons.append((0.0, 0.0, 1.0, b, ALTITUDE, "min altitude"))
            # the grid's cell lookup (_Grid.cell) written out
            gx0, gy0, ginv, gnx, gny, gcells, gout = self._gridk
            fx = (px - gx0) * ginv
            fy = (py - gy0) * ginv
            if fx >= 0.0 and fy >= 0.0 and fx < gnx and fy < gny:
                inside, near_segs, near_circles = gcells[int(fx) * gny + int(fy)]
            else:
                inside, near_segs, near_circles = gout
            if inside < 0:
                inside = self._inside(px, py)
            if inside:
                vb_xy = self._vxybound
                reach = self._reach_fence
                for ax, ay, dx, dy, iL2, flip, nx0, ny0, label in near_segs:
                    t = ((px - ax) * dx + (py - ay) * dy) * iL2
                    mid = 0.0 < t < 1.0
                    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
                    rx, ry = px - ax - t * dx, py - ay - t * dy
                    rho = math.hypot(rx, ry)
                    if mid and rho < flip and rx * nx0 + ry * ny0 < 0.0:
                        # on the unsafe side of the segment's line (only possible between a
                        # circle's arc and its inscribed chord): signed, push back in
                        nx, ny, rho = nx0, ny0, -rho
                    elif rho > 1e-9:
                        nx, ny = rx / rho, ry / rho
                    else:
                        nx, ny = nx0, ny0
                    D = rho + lag * (nx * vx + ny * vy) - fence_m
                    if D > reach:
                        continue
                    if D >= 0.0:
                        s_, t_ = _sqrt(bxy2 * D), D / T
                        b = -(t_ if t_ < s_ else s_)
                    else:
                        s_, t_ = _sqrt(-bxy2 * D), -D / T
                        b = t_ if t_ < s_ else s_
                    if b > vb_xy:
                        cons.append((nx, ny, 0.0, b, FENCE, label))
                for k, ccx, ccy, r in near_circles:
                    rx, ry = px - ccx, py - ccy
                    dc = math.hypot(rx, ry)
                    nx, ny = (rx / dc, ry / dc) if dc > 1e-9 else (1.0, 0.0)
                    D = dc - r + lag * (nx * vx + ny * vy) - fence_m
                    b = -cap(D, bxy2, T)
                    if b > vb_xy:
                        cons.append((nx, ny, 0.0, b, FENCE, f"exclusion circle {k}"))
            else:
                out.append(_iv(FENCE_BREACH, 0.0, _D_BREACH))

        n_sep = 0
        if tm:
            n_fence = len(cons)
            bmix2 = self._bmix2
            age_rate = self._age_rate
            far = self._reach + self._vbound
            for j, (tp, tv, ta, tid) in enumerate(tm):
                age = ta if ta > 0.0 else 0.0
                if age > tmax_age:
                    age = tmax_age
                infl = age_rate * age
                # Where the teammate is now if it kept its reported velocity; the keep-out
                # still grows by max speed x age around that point (it may have done
                # anything since), but the direction to it is right in the common case
                # (both flying fast: the reported position can lie behind us).
                rx = px - tp[0] - tv[0] * age
                ry = py - tp[1] - tv[1] * age
                rz = pz - tp[2] - tv[2] * age
                rho = _sqrt(rx * rx + ry * ry + rz * rz)
                if rho - dmin - infl > far:
                    continue
                if rho > 1e-9:
                    nx, ny, nz = rx / rho, ry / rho, rz / rho
                else:
                    # coincident: split along x by drone id, so the two choose opposite ways
                    ints = own_id.__class__ is int and tid.__class__ is int
                    first = own_id > tid if ints else j % 2 == 0
                    nx, ny, nz = (1.0, 0.0, 0.0) if first else (-1.0, 0.0, 0.0)
                w = nx * (vx - tv[0]) + ny * (vy - tv[1]) + nz * (vz - tv[2])
                D = rho + lag * w - dmin - sep_m - infl
                b2 = bxy2 if nz * nz < 1e-6 else bmix2
                b = -share * cap(D, b2, T)
                bm = vmax * math.hypot(nx, ny) + vzmax * abs(nz)
                if bm < b:
                    b = bm
                label = (j, age)  # formatted only if the limit acts
                if rho < dmin + infl:
                    cons.append((nx, ny, nz, b if b >= 0.0 else 0.0, SEPARATION_HARD, label))
                elif b > vb:
                    cons.append((nx, ny, nz, b, SEPARATION, label))
            # Projection order = priority, the last wins a conflict: separation first, then
            # the person envelope, the fence (a drone pinned against it keeps it; the
            # teammate's own half of the separation still opens the gap), the person core.
            if n_fence:
                cons = cons[n_fence:] + cons[:n_fence]
            n_sep = len(cons) - n_fence

        if person is not None:
            page = now - pt
            if page < 0.0:
                page = 0.0
            pvs = math.hypot(pv[0], pv[1])
            vp = pmax if pmax > pvs else pvs
            sig = pstd if _isfinite(pstd) and pstd > 0.0 else 0.0
            top0 = pp[2] + phead + pabove
            R0 = rko + vp * page
            # Two layers. The envelope (margin + k sigma) yields to the fence: pinned
            # against the fence by an estimate that merely might charge, the drone keeps
            # the fence. The core (the configured cylinder + 1 sigma + staleness, still
            # assuming the person may close at full speed) wins over everything.
            infl = pstdk * sig
            env, core = self._person_limits(px, py, pz, vx, vy, vz, pp, vp, R0, top0, infl,
                                            sig, pmargin, vmax, vzmax)
            if env is not None:
                if n_sep < len(cons):
                    # Does the keep-out push through a fence or altitude limit? A cheap
                    # upper bound of the envelope's slack (the most e.u a command can
                    # reach, each fence half-plane taken alone, minus the bound): only when
                    # it runs low is a better plane looked for (_escape_plane).
                    ex, ey, ez, be = env
                    axy = math.hypot(ex, ey)
                    reach_xy = vmax * axy
                    hi_z = vzmax
                    for nx, ny, nz, b, _k, _l in cons[n_sep:]:
                        if nz == 0.0:
                            d = ex * nx + ey * ny
                            if vmax * d < b * axy and -vmax < b < vmax:
                                r = b * d + _sqrt(vmax * vmax - b * b) * abs(ex * ny - ey * nx)
                                if r < reach_xy:
                                    reach_xy = r
                        elif nz < 0.0 and -b < hi_z:
                            hi_z = -b
                    # (only where a fence or altitude limit is what takes the slack away)
                    if (reach_xy + ez * hi_z - be < _ESCAPE_SLACK_M_S and
                            (reach_xy < vmax * axy or (ez > 0.0 and hi_z < vzmax))):
                        env, core = self._escape_plane(
                            env, core, cons[n_sep:], px, py, pz, vx, vy, vz, pp, vp,
                            R0 + infl, top0 + infl, pmargin, R0 + sig, top0 + sig, vmax,
                            vzmax)
                if env is not None:
                    cons.insert(n_sep, (*env, PERSON, (-1, page)))
                if core is not None:
                    cons.append((*core, PERSON, (-2, page)))

        # --- accel shaping ball ----------------------------------------------------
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
            out.append(_iv(ACCEL, shaped, _D_ACCEL))
        # the speed limits hold after the push, and when the vehicle is already faster
        ux, uy, uz = _speed_limits(ux, uy, uz, vmax, vzmax)

        if not cons:
            return self._finish(t_out, ux, uy, uz, wr, cy, sy, out)

        # --- cyclic projection onto the half-spaces ---------------------------------
        # The first pass usually finds nothing to cut (limits near but not binding): then
        # the command stands and no limit has acted.
        for nx, ny, nz, b, _k, _l in cons:
            if b - (nx * ux + ny * uy + nz * uz) > 1e-12:
                break
        else:
            return self._finish(t_out, ux, uy, uz, wr, cy, sy, out)
        amounts = [0.0] * len(cons)
        u0 = (ux, uy, uz)
        for it in range(passes + 4):
            moved = False
            i = 0
            for nx, ny, nz, b, _k, _l in cons:
                viol = b - (nx * ux + ny * uy + nz * uz)
                if viol > 1e-12:
                    ux += viol * nx
                    uy += viol * ny
                    uz += viol * nz
                    amounts[i] += viol
                    moved = True
                i += 1
            if not moved:
                break
            if it == 1:
                # Still moving after two passes: a narrow wedge, where cyclic projection
                # crawls. Guess the active set (the limits that acted and are tight or cut
                # now) and solve the projection of u0 on it exactly; if the KKT conditions
                # hold that is the answer, else the passes go on (and the exact solver
                # over subsets below takes over).
                S = []
                i = 0
                for nx, ny, nz, b, _k, _l in cons:
                    if amounts[i] > 0.0 and b - (nx * ux + ny * uy + nz * uz) > -1e-6:
                        S.append(i)
                    i += 1
                if len(S) > 3:
                    S = sorted(S, key=amounts.__getitem__, reverse=True)[:3]
                sol = _kkt(u0, cons, S, vmax, vzmax)
                if sol is not None:
                    (ux, uy, uz), amounts = sol
                    moved = False
                    break
            if it < passes:
                # Re-apply the speed limits between passes (the half-spaces come last).
                ux, uy, uz = _speed_limits(ux, uy, uz, vmax, vzmax)
        worst = 0.0
        if moved:  # (else the last pass found every limit met)
            for nx, ny, nz, b, _k, _l in cons:
                viol = b - (nx * ux + ny * uy + nz * uz)
                if viol > worst:
                    worst = viol
        if worst > 1e-6:
            # Cyclic projection converges slowly in narrow wedges: solve the projection
            # exactly on the few limits that acted (the optimum of a 3-D projection has at
            # most 3 active limits).
            sol = _exact_projection(u0, cons, amounts, vmax, vzmax)
            if sol is not None:
                (ux, uy, uz), amounts = sol
                worst = 0.0
        i = 0
        for _nx, _ny, _nz, _b, kind, label in cons:
            a = amounts[i]
            i += 1
            if a > 0.0:
                if label.__class__ is tuple:
                    j, age = label
                    label = (f"teammate {j} (age {age:.2f} s)" if j >= 0 else
                             f"person {'envelope' if j == -1 else 'core'} (age {age:.2f} s)")
                out.append(_iv(kind, a, label))
        if worst > 1e-6:
            out.append(_iv(INFEASIBLE, worst, _D_INFEASIBLE))
        return self._finish(t_out, ux, uy, uz, wr, cy, sy, out)

    def _finish(self, t, ux, uy, uz, wr, cy, sy, out):
        hx, hy = cy * ux + sy * uy, -sy * ux + cy * uy
        if not _isfinite(hx + hy + uz + wr):  # absurd (finite but huge) inputs overflowed
            return self._hold(t, "input values out of range")
        o = _new(VelocityCommand)  # skips the frozen __init__'s __setattr__ per field
        d = o.__dict__
        d["t_s"] = t
        d["velocity_heading_m_s"] = (hx, hy, uz)
        d["yaw_rate_rad_s"] = wr
        return o, out


