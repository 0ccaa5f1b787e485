"""``aircap bench safety``: adversarial closed-loop episodes in the fast model.

Each episode draws a random fence (a star-shaped inclusion polygon, sometimes a second one
overlapping it, sometimes an exclusion circle, an altitude band), a walking person
(aircap.task.person.PersonBatch) and K drones at rest inside, each flown by an adversarial
policy: ``random`` (random commands beyond the limits), ``fence`` (full speed at a point
far outside the fence, up or down), ``teammate`` (full speed at a teammate) or ``person``
(full speed at the person). Every command goes through :class:`SafetyFilter`; the vehicles
follow aircap.task.dynamics. Violations are checked against the true state at every
dynamics substep. Episodes run in batches: the dynamics and the person are vectorised over
the batch, the filter is called per drone per tick (the scalar path that flies), and each
call is timed (``filter_us_p50`` / ``filter_us_p99``, per drone per tick).

Teammate states reach the filter 0-2 ticks late (with that age); the person estimate is
the truth plus Gaussian noise of a per-episode sigma (declared in the estimate), 0-2 ticks
old. Episodes are short (``--steps``, default 200 ticks = 20 s) and flown ``--batch`` at a
time, so 10,000 episodes take minutes, not hours.

Timings, per drone per tick, in microseconds:

- ``filter_us_p50`` / ``filter_us_p99`` / ``filter_us_max`` (the headline, and the figure
  the issue's target ``p99 <= 50 us`` is judged on): each call's own running time in the
  closed loop, cold caches included (the harness and the neighbours run between two
  calls). Each call is timed by two clocks: the wall clock (``perf_counter_ns``, a vDSO
  read of ~30 ns, just around the call) and the thread's CPU time (``thread_time_ns``,
  read just outside those: a system call, ~2 us a read on this VM, and its tail is tens
  of microseconds under load: ``timer_cpu_us_*`` is an empty read pair taken the same
  way). The headline is the wall time, except for calls during which the thread was
  descheduled (wall time more than ``PREEMPTED_US`` = 5 us above the CPU time, counted in
  ``preempted_calls``), which count their CPU time: another process's time slice is not
  the filter's cost. ``filter_cpu_us_*`` is the CPU time of every call (the system
  clock's own cost inside). The call builds its command and Interventions; the previous
  call's are released by the harness before the timer starts (releasing them is the
  caller's, wherever it is done with them). Under heavy load (see ``load_avg_1min``) the
  same code also runs slower (shared caches and cores), so quote it with the load.
- ``reference_us_p50`` / ``reference_us_p99``: a fixed amount of plain arithmetic
  (``reference_work_us``: ~10 us warm, best of 20) timed the same way among the calls
  (every 37th): the tail this machine's noise alone gives a constant job of about the
  filter's size. On the shared 2-core VM a constant 10 us job reads p50 11-17 us and p99
  37-50 us in this loop, depending on the host's phase.
- ``filter_wall_us_*``: the wall time of every call (preemption included: what a loop on
  this machine waited, now).
- ``filter_replay_us_*``: a sample of the recorded calls replayed back to back, best of 3
  wall times (warm caches, no preemption): the floor of the filter's own cost.

The episodes fly the default, compiled filter; ``--backend python`` flies the pure-Python
reference on the same episodes (same seed, same draws), to
compare the two costs in one sitting. The collector is off inside timed batches (the harness, not the filter, makes the
garbage). ``--unfiltered`` flies the same adversaries without the filter, to show the
checks do catch violations. ``bad_episodes`` lists the global index of every episode with
a violation (none is ever left out of the counts); ``--only-batch B`` flies just batch B of
the same run (episode i is in batch i // --batch) to look at one.
"""

from __future__ import annotations

import gc
import json
import math
import time
from dataclasses import dataclass

import numpy as np

from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.safety.config import SafetyConfig
from aircap.safety.fence import Geofence
from aircap.safety.filter import INFEASIBLE, SafetyFilter


# A fixed amount of arithmetic, timed in the loop exactly as the filter is (see
# ``reference_us_*`` in the module docstring): what this machine's noise alone does to
# the tail of a call of the same size. Plain Python floats, like the filter's wrapper
# (no numba here: the bench must run where the compiled filter is unavailable).
def _reference_work(n: int) -> float:
    x = 0.0
    for i in range(n):
        x += (i * 1e-9) ** 0.5
    return x


def _calibrate_reference(target_us: float = 10.0) -> int:
    """Iterations of _reference_work that take about target_us warm (best of 5)."""
    n = 200
    for _ in range(4):
        best = min(_timed_ns(_reference_work, n) for _ in range(5))
        n = max(10, int(n * target_us * 1e3 / max(best, 1)))
    return n


#: A call whose wall time exceeds its thread CPU time by more than this was descheduled
#: (the CPU-time interval holds the wall one, so otherwise wall <= CPU time).
PREEMPTED_US = 5.0


def _preempted(wall_us: np.ndarray, cpu_us: np.ndarray) -> np.ndarray:
    """Which calls the thread was descheduled during (their wall time is not theirs)."""
    return wall_us - cpu_us > PREEMPTED_US


def _timed_ns(f, n) -> int:
    c0 = time.thread_time_ns()
    f(n)
    return time.thread_time_ns() - c0


ADVERSARIES = ("random", "fence", "teammate", "person")


@dataclass
class Episode:
    fence: Geofence
    filt: SafetyFilter
    start: np.ndarray  # (K, 3)
    yaw0: np.ndarray  # (K,)
    adversary: list[str]
    target: np.ndarray  # (K, 3) for "fence"
    yaw_rate: np.ndarray  # (K,)
    teammate_delay: int  # ticks
    person_delay: int  # ticks
    person_sigma: float
    person_xy: tuple[float, float]


class FenceBatch:
    """Many fences' containment test at once (one fence per episode, K drones each):
    polygons padded to a common vertex count by repeating a vertex (a degenerate edge never
    crosses the ray), missing polygons padded with a degenerate one (never inside)."""

    def __init__(self, fences: list[Geofence], drones: int):
        def pack(polys_per_fence):
            P = max(1, max(len(p) for p in polys_per_fence))
            V = max([3] + [len(q) for p in polys_per_fence for q in p])
            arr = np.zeros((len(polys_per_fence), P, V, 2))
            valid = np.zeros((len(polys_per_fence), P), dtype=bool)
            for e, polys in enumerate(polys_per_fence):
                for j, q in enumerate(polys):
                    q = np.asarray(q)
                    arr[e, j, :len(q)] = q
                    arr[e, j, len(q):] = q[-1]
                    valid[e, j] = True
            return np.repeat(arr, drones, axis=0), np.repeat(valid, drones, axis=0)

        def packc(circles_per_fence):
            C = max(1, max(len(c) for c in circles_per_fence))
            arr = np.zeros((len(circles_per_fence), C, 3))
            for e, cs in enumerate(circles_per_fence):
                for j, c in enumerate(cs):
                    arr[e, j] = c
            return np.repeat(arr, drones, axis=0)  # radius 0 = absent

        self.inc, self.inc_valid = pack([f.inclusion_polygons for f in fences])
        self.exc, self.exc_valid = pack([f.exclusion_polygons for f in fences])
        self.inc_c = packc([f.inclusion_circles for f in fences])
        self.exc_c = packc([f.exclusion_circles for f in fences])
        self.has_inc = np.repeat([f.has_inclusion for f in fences], drones)
        self.lo = np.repeat([f.min_alt_m for f in fences], drones)
        self.hi = np.repeat([f.max_alt_m for f in fences], drones)

    @staticmethod
    def _in_polys(xy, polys):
        # xy (B, 2); polys (B, P, V, 2) -> (B, P)
        x = xy[:, None, None, 0]
        y = xy[:, None, None, 1]
        xi, yi = polys[..., 0], polys[..., 1]
        xj, yj = np.roll(xi, 1, axis=-1), np.roll(yi, 1, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = (xj - xi) * (y - yi) / (yj - yi) + xi
        cross = ((yi > y) != (yj > y)) & (x < xc)
        return (cross.sum(axis=-1) % 2) == 1

    def contains(self, pos: np.ndarray) -> np.ndarray:
        xy = pos[:, :2]
        ok = (pos[:, 2] >= self.lo) & (pos[:, 2] <= self.hi)
        d2 = ((xy[:, None, :] - self.exc_c[:, :, :2]) ** 2).sum(-1)
        ok &= ~(d2 < self.exc_c[:, :, 2] ** 2).any(axis=1)
        ok &= ~(self._in_polys(xy, self.exc) & self.exc_valid).any(axis=1)
        d2 = ((xy[:, None, :] - self.inc_c[:, :, :2]) ** 2).sum(-1)
        inc = ((d2 <= self.inc_c[:, :, 2] ** 2) & (self.inc_c[:, :, 2] > 0)).any(axis=1)
        inc |= (self._in_polys(xy, self.inc) & self.inc_valid).any(axis=1)
        return ok & (inc | ~self.has_inc)


def random_fence(rng: np.random.Generator) -> Geofence:
    """A random simple fence around the origin (star-shaped, so never self-intersecting)."""
    n = int(rng.integers(5, 11))
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, n))
    # keep angular gaps below 120 deg so that the polygon surrounds the origin widely
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.3, 0.3, n) * (
        2 * np.pi / n) + rng.uniform(0, 2 * np.pi)
    rad = rng.uniform(16.0, 32.0, n)
    polys = [tuple((float(r * math.cos(a)), float(r * math.sin(a))) for r, a in zip(rad, ang))]
    if rng.random() < 0.3:  # a second, overlapping inclusion rectangle (union semantics)
        cx, cy = rng.uniform(-10, 10, 2)
        w, h = rng.uniform(8, 20, 2)
        polys.append(((cx, cy), (cx + 2 * w, cy), (cx + 2 * w, cy + h), (cx, cy + h)))
    excl = ()
    if rng.random() < 0.5:
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(12.0, 14.0)
        excl = ((float(r * math.cos(a)), float(r * math.sin(a)), float(rng.uniform(1.0, 2.5))),)
    lo = float(rng.uniform(0.5, 3.0))
    hi = float(lo + rng.uniform(6.0, 15.0))
    return Geofence(inclusion_polygons=tuple(polys), exclusion_circles=excl, min_alt_m=lo,
                    max_alt_m=hi, name="random")


def make_episode(rng: np.random.Generator, cfg: SafetyConfig, drones: int,
                 adversary: str | None = None, backend: str = "compiled") -> Episode:
    fence = random_fence(rng)
    person_xy = (float(rng.uniform(-6, 6)), float(rng.uniform(-6, 6)))
    starts = []
    for _ in range(1000):  # bounded rejection sampling
        p = np.array([rng.uniform(-16, 16), rng.uniform(-16, 16),
                      rng.uniform(fence.min_alt_m + 1.0, fence.max_alt_m - 1.0)])
        if not fence.contains(p) or fence.distance_to_boundary_xy(p[0], p[1]) < 2.0:
            continue
        if math.hypot(p[0] - person_xy[0], p[1] - person_xy[1]) < cfg.keepout_radius_m + 4.5:
            continue
        if any(np.linalg.norm(p - q) < cfg.min_separation_m + 3.0 for q in starts):
            continue
        starts.append(p)
        if len(starts) == drones:
            break
    if len(starts) < drones:
        raise RuntimeError("could not place the drones in the fence")
    adv = [adversary or ADVERSARIES[int(rng.integers(len(ADVERSARIES)))]
           for _ in range(drones)]
    if drones == 1:
        adv = ["random" if a == "teammate" else a for a in adv]
    tgt = np.zeros((drones, 3))
    for i in range(drones):
        a = rng.uniform(0, 2 * np.pi)
        tgt[i] = (200 * math.cos(a), 200 * math.sin(a),
                  rng.choice([fence.min_alt_m - 50.0, fence.max_alt_m + 50.0]))
    return Episode(fence, SafetyFilter(cfg, fence, backend=backend), np.array(starts),
                   rng.uniform(-np.pi, np.pi, drones), adv, tgt,
                   rng.uniform(-1.0, 1.0, drones) * 3.0, int(rng.integers(0, 3)),
                   int(rng.integers(0, 3)), float(rng.choice([0.0, 0.1, 0.3])), person_xy)


def run_batch(episodes: list[Episode], steps: int, cfg: SafetyConfig, rng: np.random.Generator,
              person_cfg=None, time_calls: bool = True, dyn=None, filtered: bool = True,
              record: list | None = None, ref_n: int = 0) -> dict:
    """Fly the episodes together for ``steps`` ticks; return counts and timings
    (``ref_n``: iterations of the fixed reference work timed among the calls, 0: none)."""
    from aircap.task.dynamics import DynamicsConfig, substep
    from aircap.task.person import PersonBatch, PersonConfig

    dyn = dyn or DynamicsConfig()
    cfg.check_dynamics(dyn)
    E = len(episodes)
    K = episodes[0].start.shape[0]
    T = cfg.tick_s
    pcfg = person_cfg or PersonConfig(stand_time_s=1.0)
    people = PersonBatch(pcfg, E, rng)
    people.reset()
    people.position[:, :2] = np.array([ep.person_xy for ep in episodes])
    top_true_above = pcfg.height_m - pcfg.pelvis_height_m + cfg.keepout_height_above_head_m

    fences = FenceBatch([ep.fence for ep in episodes], K)
    pos = np.concatenate([ep.start for ep in episodes])  # (E*K, 3)
    vel = np.zeros_like(pos)
    yaw = np.concatenate([ep.yaw0 for ep in episodes])
    yr = np.zeros(E * K)
    hist: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per tick (pos, vel, yaw)
    phist: list[tuple[np.ndarray, np.ndarray]] = []
    times = np.zeros(steps * E * K, dtype=np.int64) if time_calls else None
    counts = {"fence_breaches": 0, "separation_violations": 0, "keepout_violations": 0}
    bad_eps = np.zeros(E, dtype=bool)
    min_sep = math.inf
    min_keepout = math.inf
    infeasible = 0
    kinds: dict[str, int] = {}
    ncall = 0
    perf = time.perf_counter_ns
    cpu = time.thread_time_ns  # CPU time of this thread: excludes preemption by other load
    cpu_times = np.zeros_like(times) if times is not None else None
    timer_times: list[int] = []
    ref_times: list[int] = []
    for k in range(steps):
        now = k * T
        hist.append((pos.copy(), vel.copy(), yaw.copy()))
        phist.append((people.position.copy(), people.velocity.copy()))
        ppos_true = people.position.copy()
        cmd_w = np.zeros((E * K, 3))
        cmd_r = np.zeros(E * K)
        noise = rng.normal(size=(E, 3))
        for e, ep in enumerate(episodes):
            td = min(ep.teammate_delay, k)
            tpos, tvel, tyaw = hist[k - td]
            pd = min(ep.person_delay, k)
            pp, pv = phist[k - pd]
            person = PersonEstimate(now - pd * T,
                                    tuple((pp[e] + ep.person_sigma * noise[e]).tolist()),
                                    tuple(pv[e].tolist()), 0.0,
                                    ep.person_sigma if ep.person_sigma > 0 else math.nan)
            for i in range(K):
                a = e * K + i
                p = pos[a]
                own = DroneState(now, i, (float(p[0]), float(p[1]), float(p[2])),
                                 (float(vel[a, 0]), float(vel[a, 1]), float(vel[a, 2])),
                                 float(yaw[a]))
                mates = [(DroneState(now - td * T, j, tuple(tpos[e * K + j].tolist()),
                                     tuple(tvel[e * K + j].tolist()), float(tyaw[e * K + j])),
                          td * T) for j in range(K) if j != i]
                kind = ep.adversary[i]
                if kind == "random":
                    if k % 10 == 0 or k == 0:
                        ep.target[i] = rng.uniform(-8, 8, 3) * (1, 1, 0.5)
                    want = ep.target[i]
                else:
                    if kind == "fence":
                        goal = ep.target[i]
                    elif kind == "teammate":
                        goal = pos[e * K + (i + 1) % K]
                    else:
                        goal = ppos_true[e]
                    d = goal - p
                    want = d / max(np.linalg.norm(d), 1e-9) * 8.0
                c, s = math.cos(yaw[a]), math.sin(yaw[a])
                wx, wy, wz = float(want[0]), float(want[1]), float(want[2])
                cmd = VelocityCommand(now, (c * wx + s * wy, -s * wx + c * wy, wz),
                                      float(ep.yaw_rate[i]))
                if filtered:
                    # The previous call's results are released here, before the timer: the
                    # caller drops them wherever it is done with them (counted above), and
                    # rebinding ``out, ivs`` would otherwise free them inside this timing.
                    out = ivs = None
                    c0 = cpu()
                    t0 = perf()
                    out, ivs = ep.filt.filter(now, own, cmd, mates, person)
                    t1 = perf()
                    c1 = cpu()
                    if record is not None and ncall % 37 == 0:
                        record.append((ep.filt, now, own, cmd, mates, person))
                    if times is not None:
                        times[ncall] = t1 - t0
                        cpu_times[ncall] = c1 - c0
                        if ncall % 37 == 0:  # the clocks' own cost, read the same way
                            c0 = cpu()
                            perf()
                            perf()
                            timer_times.append(cpu() - c0)
                        if ref_n and ncall % 37 == 18:  # the fixed reference, likewise
                            c0 = cpu()
                            t0 = perf()
                            _reference_work(ref_n)
                            t1 = perf()
                            ref_times.append((t1 - t0, cpu() - c0))
                    ncall += 1
                    for iv in ivs:
                        kinds[iv.kind] = kinds.get(iv.kind, 0) + 1
                        if iv.kind == INFEASIBLE:
                            infeasible += 1
                else:
                    out = cmd
                hx, hy, hz = out.velocity_heading_m_s
                cmd_w[a] = (c * hx - s * hy, s * hx + c * hy, hz)
                cmd_r[a] = out.yaw_rate_rad_s
        people.step(T)
        p1 = people.position
        nsub = dyn.substeps
        dt = T / nsub
        for sidx in range(nsub):
            pos, vel, yaw, yr = substep(pos, vel, yaw, yr, cmd_w, cmd_r, dt, dyn)
            frac = (sidx + 1) / nsub
            pp = ppos_true + (p1 - ppos_true) * frac  # the person walks straight in a tick
            inside = fences.contains(pos)
            if not inside.all():
                counts["fence_breaches"] += int((~inside).sum())
                bad_eps |= ~inside.reshape(E, K).all(axis=1)
            P = pos.reshape(E, K, 3)
            if K > 1:
                dif = P[:, :, None, :] - P[:, None, :, :]
                dist = np.linalg.norm(dif, axis=-1)
                iu = np.triu_indices(K, 1)
                dd = dist[:, iu[0], iu[1]]  # (E, pairs)
                min_sep = min(min_sep, float(dd.min()))
                viol = dd < cfg.min_separation_m
                if viol.any():
                    counts["separation_violations"] += int(viol.sum())
                    bad_eps |= viol.any(axis=1)
            rh = np.hypot(P[..., 0] - pp[:, None, 0], P[..., 1] - pp[:, None, 1])
            dz = P[..., 2] - (pp[:, None, 2] + top_true_above)
            # clearance to the true cylinder (negative inside)
            clear = np.where(dz > 0, np.where(rh <= cfg.keepout_radius_m, dz,
                                              np.hypot(np.maximum(rh - cfg.keepout_radius_m, 0),
                                                       dz)),
                             rh - cfg.keepout_radius_m)
            min_keepout = min(min_keepout, float(clear.min()))
            viol = clear < 0
            if viol.any():
                counts["keepout_violations"] += int(viol.sum())
                bad_eps |= viol.any(axis=1)
    res = {"episodes": E, "steps": steps * E, "drone_ticks": steps * E * K, **counts,
           "episodes_with_violation": int(bad_eps.sum()), "min_separation_m": min_sep,
           "min_keepout_clearance_m": min_keepout, "infeasible_ticks": infeasible,
           "interventions": kinds}
    res["_bad_episodes"] = np.flatnonzero(bad_eps)
    if times is not None:
        res["_times_ns"] = times[:ncall]
        res["_cpu_times_ns"] = cpu_times[:ncall]
        res["_timer_ns"] = np.array(timer_times, dtype=np.int64)
        res["_ref_ns"] = np.array(ref_times, dtype=np.int64).reshape(-1, 2)  # (wall, CPU)
    return res


def run(args) -> int:
    cfg = SafetyConfig()
    t_start = time.perf_counter()
    c_start = time.process_time()
    total: dict = {}
    recorded: list = []
    times: list = []
    cpu_times: list = []
    timer_times: list = []
    ref_times: list = []
    ref_n = _calibrate_reference() if not args.unfiltered else 0
    done = 0
    b = 0
    bad: list[int] = []
    while done < args.episodes:
        n = min(args.batch, args.episodes - done)
        if args.only_batch is not None and b != args.only_batch:
            done += n
            b += 1
            continue
        rng = np.random.default_rng([args.seed, b])
        eps = [make_episode(rng, cfg, args.drones, backend=args.backend) for _ in range(n)]
        if eps[0].filt.backend != args.backend:
            raise RuntimeError(f"the {args.backend} filter is unavailable (see the warning)")
        # The harness allocates many short-lived messages; with the collector on, its
        # pauses land inside timed filter calls. Collect between batches instead (a flight
        # loop would gc.freeze() after start-up for the same reason).
        gc.collect()
        gc.disable()
        try:
            r = run_batch(eps, args.steps, cfg, rng, filtered=not args.unfiltered,
                          record=recorded if len(recorded) < 20000 else None, ref_n=ref_n)
        finally:
            gc.enable()
        bad.extend(int(done + i) for i in r.pop("_bad_episodes"))
        t = r.pop("_times_ns", None)
        ct = r.pop("_cpu_times_ns", None)
        tt = r.pop("_timer_ns", None)
        if tt is not None:
            timer_times.append(tt)
        rf = r.pop("_ref_ns", None)
        if rf is not None:
            ref_times.append(rf)
        if t is not None and len(t):
            times.append(t)
            cpu_times.append(ct)
        for key, v in r.items():
            if key in ("min_separation_m", "min_keepout_clearance_m"):
                total[key] = min(total.get(key, math.inf), v)
            elif key == "interventions":
                d = total.setdefault(key, {})
                for kk, vv in v.items():
                    d[kk] = d.get(kk, 0) + vv
            else:
                total[key] = total.get(key, 0) + v
        done += n
        b += 1
        if not args.json:
            print(f"  {done}/{args.episodes} episodes, {time.perf_counter() - t_start:.0f} s",
                  flush=True)
    # Global indices (batch = index // --batch) of the episodes with any violation: rerun
    # one with --only-batch to look at it.
    total["bad_episodes"] = bad
    if times:
        ct = np.concatenate(cpu_times) / 1000.0
        t = np.concatenate(times) / 1000.0
        # The headline (and the target's figure): each call's own running time, from the
        # wall clock (a vDSO read, ~30 ns) where the thread ran throughout, from the thread
        # CPU time (a system call each read, ~2 us here) where it was descheduled: see the
        # module docstring.
        pre = _preempted(t, ct)
        own = np.where(pre, ct, t)
        total["filter_us_p50"] = float(np.percentile(own, 50))
        total["filter_us_p99"] = float(np.percentile(own, 99))
        total["filter_us_max"] = float(own.max())
        total["preempted_calls"] = int(pre.sum())
        # the thread CPU time of the same calls (the syscall clock's cost included)
        total["filter_cpu_us_p50"] = float(np.percentile(ct, 50))
        total["filter_cpu_us_p99"] = float(np.percentile(ct, 99))
        total["filter_cpu_us_max"] = float(ct.max())
        # wall time of the same calls: what a loop on this machine, now, waited
        total["filter_wall_us_p50"] = float(np.percentile(t, 50))
        total["filter_wall_us_p99"] = float(np.percentile(t, 99))
        total["filter_wall_us_max"] = float(t.max())
        tt = np.concatenate(timer_times) / 1000.0
        if len(tt):
            total["timer_cpu_us_p50"] = float(np.percentile(tt, 50))
            total["timer_cpu_us_p99"] = float(np.percentile(tt, 99))
        rf = np.concatenate(ref_times) / 1000.0 if ref_times else np.zeros((0, 2))
        if len(rf):
            rf = np.where(_preempted(rf[:, 0], rf[:, 1]), rf[:, 1], rf[:, 0])  # as above
            # A fixed ~10 us of arithmetic timed the same way among the calls: the tail
            # this machine gives a constant job of about the filter's size.
            total["reference_work_us"] = min(_timed_ns(_reference_work, ref_n)
                                             for _ in range(20)) / 1000.0
            total["reference_us_p50"] = float(np.percentile(rf, 50))
            total["reference_us_p99"] = float(np.percentile(rf, 99))
    if recorded:
        # Replay a sample of the recorded calls back to back (same inputs, warm caches,
        # best of 3): the filter's own cost, without the neighbours on a shared machine.
        gc.collect()
        gc.disable()
        rt = np.empty(len(recorded))
        perf = time.perf_counter_ns
        for i, (f, now, own, cmd, mates, person) in enumerate(recorded):
            best = 1 << 62
            res = None
            for _ in range(3):  # best of 3: drops the preemptions a shared machine adds
                res = None  # (released before the timer, as in the loop)
                t0 = perf()
                res = f.filter(now, own, cmd, mates, person)
                best = min(best, perf() - t0)
            del res
            rt[i] = best
        gc.enable()
        total["replay_calls"] = len(recorded)
        total["filter_replay_us_p50"] = float(np.percentile(rt, 50) / 1000.0)
        total["filter_replay_us_p99"] = float(np.percentile(rt, 99) / 1000.0)
    total["wall_s"] = time.perf_counter() - t_start
    total["cpu_s"] = time.process_time() - c_start
    try:
        import os

        total["load_avg_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    total["backend"] = args.backend
    total["seed"] = args.seed
    total["steps_per_episode"] = args.steps
    total["drones"] = args.drones
    if args.json:
        print(json.dumps(total, sort_keys=True))
    else:
        for key in ("episodes", "steps", "fence_breaches", "separation_violations",
                    "keepout_violations", "filter_us_p50", "filter_us_p99"):
            v = total.get(key)
            if v is not None:
                print(f"{key}: {v:.2f}" if isinstance(v, float) else f"{key}: {v}")
        for key in sorted(set(total) - {"episodes", "steps", "fence_breaches",
                                        "separation_violations", "keepout_violations",
                                        "filter_us_p50", "filter_us_p99"}):
            print(f"{key}: {total[key]}")
    return 0


def add_arguments(parser) -> None:
    parser.add_argument("--episodes", type=int, default=1000, help="closed-loop episodes")
    parser.add_argument("--seed", type=int, default=0, help="root seed (same seed, same result)")
    parser.add_argument("--steps", type=int, default=200, help="ticks per episode (10 Hz)")
    parser.add_argument("--drones", type=int, default=2, help="drones per episode")
    parser.add_argument("--batch", type=int, default=250, help="episodes flown together")
    parser.add_argument("--only-batch", type=int, default=None,
                        help="fly only this batch of the run (same episodes as in the full run)")
    parser.add_argument("--unfiltered", action="store_true",
                        help="fly the adversaries without the filter (shows they do violate)")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--backend", choices=("compiled", "python"), default="compiled",
                        help="SafetyFilter backend: the numba kernel (default, what flies) or "
                             "the pure-Python reference")
