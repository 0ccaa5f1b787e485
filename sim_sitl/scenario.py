"""SITL scenarios from TOML: vehicles, spawn points, fence, person, duration and faults.

Example (``docs/examples/scenario_faults.toml`` has every field)::

    [scenario]
    name = "two drones, lossy link"
    duration_s = 120.0
    dynamics = "jsbsim"          # or "kinematic" (PX4-like vehicles; Tellos are kinematic)
    autopilot = "px4"            # or "ardupilot" (ArduCopter-like MAVLink vehicles)
    seed = 7                     # fault randomness (links, wind, GPS)

    [person]
    seed = 3
    static = false

    [[vehicle]]
    kind = "px4"                 # or "tello"
    spawn_enu_m = [0.0, -8.0, 0.0]
    yaw_deg = 90.0
    battery = { capacity_mah = 300.0 }   # a battery that runs out

    [fence]                      # inline polygon (ENU m) or file = "fence.plan"
    polygon_enu_m = [[-30, -30], [30, -30], [30, 30], [-30, 30]]
    max_alt_m = 25.0
    action = "land"              # GF_ACTION: none, warn, hold, return, terminate, land

    [faults.link]
    loss_pct = 5.0
    latency_ms = 20.0
    jitter_ms = 5.0
    drop_windows = [[30.0, 33.0]]

    [faults.gps]
    noise_std_m = 0.3
    drift_m_per_sqrt_s = 0.02
    dropout_windows = [[60.0, 70.0]]

    [faults.wind]
    mean_enu_m_s = [3.0, 0.0, 0.0]
    gust_std_m_s = 1.0
    gust_tau_s = 2.0

Every problem is a :class:`ScenarioError` (a ``ValueError``) that names the file, the field
and what to do: unknown keys, wrong types, out-of-range values, a fence file that does not
load or a spawn point outside the fence.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from .faults import BatteryConfig, GpsConfig, LinkFaultConfig, WindConfig
from .world import VehicleSpec, WorldConfig

GF_ACTIONS = {"none": 0, "warn": 1, "hold": 2, "return": 3, "terminate": 4, "land": 5}


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    world: WorldConfig
    path: str = ""


def _err(src: str, fld: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{src}: {fld}: {msg}")


def _table(src, d, fld, allowed) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise _err(src, fld, f"must be a table, got {type(d).__name__}")
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise _err(src, fld, f"unknown key(s) {', '.join(extra)}; allowed: "
                   f"{', '.join(sorted(allowed))}")
    return d


def _num(src, fld, v, lo=-math.inf, hi=math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(src, fld, f"must be a number, got {v!r}")
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise _err(src, fld, f"must be finite in [{lo}, {hi}], got {v!r}")
    return v


def _int(src, fld, v, lo, hi) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _err(src, fld, f"must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _vec(src, fld, v, n) -> tuple[float, ...]:
    if not (isinstance(v, list) and len(v) == n):
        raise _err(src, fld, f"must be a list of {n} numbers, got {v!r}")
    return tuple(_num(src, f"{fld}[{i}]", x) for i, x in enumerate(v))


def _windows(src, fld, v) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list):
        raise _err(src, fld, f"must be a list of [t0, t1] pairs, got {v!r}")
    out = []
    for i, w in enumerate(v):
        t0, t1 = _vec(src, f"{fld}[{i}]", w, 2)
        if not 0 <= t0 < t1:
            raise _err(src, f"{fld}[{i}]", f"need 0 <= t0 < t1, got [{t0}, {t1}]")
        out.append((t0, t1))
    return tuple(out)


def _addr(src, fld, v) -> tuple[str, int]:
    if not isinstance(v, str) or ":" not in v:
        raise _err(src, fld, f"must be 'host:port', got {v!r}")
    host, port = v.rsplit(":", 1)
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise _err(src, fld, f"bad port in {v!r}")
    if not host.startswith("127."):
        raise _err(src, fld, f"must be a loopback address (127.0.0.0/8), got {host!r}")
    return host, int(port)


def _build(src, fld, cls, d, convert) -> object:
    """Build a config dataclass from table ``d`` after per-field conversion."""
    names = {f.name for f in fields(cls)}
    d = _table(src, d, fld, names & set(convert))
    kw = {k: convert[k](src, f"{fld}.{k}", v) for k, v in d.items()}
    try:
        return cls(**kw)
    except ValueError as e:
        raise _err(src, fld, str(e)) from e


_BATTERY = {"capacity_mah": lambda s, f, v: _num(s, f, v, 1e-3, 1e6),
            "cells": lambda s, f, v: _int(s, f, v, 1, 12),
            "cell_full_v": lambda s, f, v: _num(s, f, v, 0.1, 5.0),
            "cell_empty_v": lambda s, f, v: _num(s, f, v, 0.1, 5.0),
            "internal_resistance_ohm": lambda s, f, v: _num(s, f, v, 0.0, 10.0),
            "hover_current_a": lambda s, f, v: _num(s, f, v, 0.0, 500.0),
            "idle_current_a": lambda s, f, v: _num(s, f, v, 0.0, 100.0),
            "initial_remaining": lambda s, f, v: _num(s, f, v, 0.0, 1.0)}
_LINK = {"loss_pct": lambda s, f, v: _num(s, f, v, 0.0, 100.0),
         "latency_ms": lambda s, f, v: _num(s, f, v, 0.0, 60_000.0),
         "jitter_ms": lambda s, f, v: _num(s, f, v, 0.0, 60_000.0),
         "drop_windows": _windows}
_GPS = {"noise_std_m": lambda s, f, v: _num(s, f, v, 0.0, 50.0),
        "drift_m_per_sqrt_s": lambda s, f, v: _num(s, f, v, 0.0, 50.0),
        "dropout_windows": _windows}
_WIND = {"mean_enu_m_s": lambda s, f, v: _vec(s, f, v, 3),
         "gust_std_m_s": lambda s, f, v: _num(s, f, v, 0.0, 15.0),
         "gust_tau_s": lambda s, f, v: _num(s, f, v, 1e-3, 1e4)}


def load_scenario(path) -> Scenario:
    p = Path(path)
    src = str(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{src}: cannot read ({e.strerror}); check the path") from e
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{src}: not valid TOML ({e}); fix the syntax") from e
    return parse_scenario(data, src, base_dir=p.parent)


def parse_scenario(data: dict, src: str = "<scenario>", base_dir: Path | None = None
                   ) -> Scenario:
    top = _table(src, data, "top level", {"scenario", "person", "vehicle", "fence", "faults",
                                           "endpoints"})
    sc = _table(src, top.get("scenario"), "scenario",
                {"name", "duration_s", "dynamics", "seed", "origin", "autopilot"})
    name = sc.get("name", "scenario")
    if not isinstance(name, str):
        raise _err(src, "scenario.name", "must be a string")
    duration = _num(src, "scenario.duration_s", sc.get("duration_s", 60.0), 0.1, 1e7)
    dynamics = sc.get("dynamics", "jsbsim")
    if dynamics not in ("jsbsim", "kinematic"):
        raise _err(src, "scenario.dynamics", f"must be 'jsbsim' or 'kinematic', got {dynamics!r}")
    seed = _int(src, "scenario.seed", sc.get("seed", 0), 0, 2**63 - 1)
    kw: dict = {"dynamics": dynamics, "seed": seed}
    autopilot = sc.get("autopilot", "px4")  # what the MAVLink vehicles speak
    if autopilot not in ("px4", "ardupilot"):
        raise _err(src, "scenario.autopilot", f"must be 'px4' or 'ardupilot', got {autopilot!r}")
    kw["autopilot"] = autopilot
    if "origin" in sc:
        lat, lon, alt = _vec(src, "scenario.origin", sc["origin"], 3)
        if not (-90 < lat < 90 and -180 <= lon <= 180):
            raise _err(src, "scenario.origin", "need [lat_deg, lon_deg, alt_m]")
        kw["origin"] = (lat, lon, alt)

    person = _table(src, top.get("person"), "person", {"seed", "static"})
    if "seed" in person:
        kw["person_seed"] = _int(src, "person.seed", person["seed"], 0, 2**63 - 1)
    if "static" in person:
        if not isinstance(person["static"], bool):
            raise _err(src, "person.static", "must be true or false")
        kw["person_static"] = person["static"]

    vehicles = top.get("vehicle", [{"kind": "px4"}])
    if not (isinstance(vehicles, list) and vehicles):
        raise _err(src, "vehicle", "must be one or more [[vehicle]] tables")
    specs = []
    for i, v in enumerate(vehicles):
        fld = f"vehicle[{i}]"
        v = _table(src, v, fld, {"kind", "spawn_enu_m", "yaw_deg", "battery", "bind_ip"})
        vk: dict = {}
        if "kind" in v:
            if v["kind"] not in ("px4", "tello"):
                raise _err(src, f"{fld}.kind", f"must be 'px4' or 'tello', got {v['kind']!r}")
            vk["kind"] = v["kind"]
        if "spawn_enu_m" in v:
            vk["spawn_enu_m"] = _vec(src, f"{fld}.spawn_enu_m", v["spawn_enu_m"], 3)
        if "yaw_deg" in v:
            vk["yaw_rad"] = math.radians(_num(src, f"{fld}.yaw_deg", v["yaw_deg"], -360, 360))
        if "battery" in v:
            vk["battery"] = _build(src, f"{fld}.battery", BatteryConfig, v["battery"], _BATTERY)
        if "bind_ip" in v:
            if not (isinstance(v["bind_ip"], str) and v["bind_ip"].startswith("127.")):
                raise _err(src, f"{fld}.bind_ip", "must be a loopback address like 127.0.0.2")
            vk["bind_ip"] = v["bind_ip"]
        try:
            specs.append(VehicleSpec(**vk))
        except ValueError as e:
            raise _err(src, fld, str(e)) from e
    kw["vehicles"] = tuple(specs)
    tello_ips = [s.bind_ip for s in specs if s.kind == "tello" and s.bind_ip]
    if len(set(tello_ips)) != len(tello_ips):
        raise _err(src, "vehicle.bind_ip", "two Tellos share an address; give each its own")

    faults = _table(src, top.get("faults"), "faults", {"link", "gps", "wind"})
    if "link" in faults:
        kw["link"] = _build(src, "faults.link", LinkFaultConfig, faults["link"], _LINK)
    if "gps" in faults:
        kw["gps"] = _build(src, "faults.gps", GpsConfig, faults["gps"], _GPS)
    if "wind" in faults:
        kw["wind"] = _build(src, "faults.wind", WindConfig, faults["wind"], _WIND)

    ep = _table(src, top.get("endpoints"), "endpoints",
                {"mocap", "mocap_hz", "follow_target", "follow_target_hz", "mav_client_base_port",
                 "mav_local_base_port", "tello_cmd_port", "tello_state_port"})
    for k in ("mav_client_base_port", "mav_local_base_port", "tello_cmd_port",
              "tello_state_port"):
        if k in ep:
            kw[k] = _int(src, f"endpoints.{k}", ep[k], 1, 65000)
    if "mocap" in ep:
        kw["mocap_addr"] = _addr(src, "endpoints.mocap", ep["mocap"])
    if "mocap_hz" in ep:
        kw["mocap_hz"] = _num(src, "endpoints.mocap_hz", ep["mocap_hz"], 0.0, 1000.0)
    if "follow_target" in ep:
        ft = ep["follow_target"]
        if not isinstance(ft, list):
            raise _err(src, "endpoints.follow_target", "must be a list of 'host:port'")
        kw["follow_target_addrs"] = tuple(_addr(src, f"endpoints.follow_target[{i}]", a)
                                          for i, a in enumerate(ft))
    if "follow_target_hz" in ep:
        kw["follow_target_hz"] = _num(src, "endpoints.follow_target_hz",
                                      ep["follow_target_hz"], 0.0, 1000.0)

    if "fence" in top:
        zones, params = _fence(src, top["fence"], kw.get("origin", WorldConfig().origin),
                               base_dir, specs)
        kw["fence_zones"] = zones
        if autopilot == "ardupilot":
            kw["ardupilot_params"] = _ardupilot_fence_params(src, params)
        else:
            kw["px4_params"] = params
    if autopilot == "ardupilot" and "mav_client_base_port" not in kw:
        # as `--autopilot ardupilot`: ArduPilot SITL's UDP output port, 14550 + i
        kw["mav_client_base_port"] = 14550
    try:
        world = WorldConfig(**kw)
    except ValueError as e:
        raise ScenarioError(f"{src}: {e}") from e
    return Scenario(name=name, duration_s=duration, world=world, path=src)


def _ardupilot_fence_params(src, px4_params) -> tuple:
    """The [fence] table's PX4 parameters as ArduCopter's: the preloaded fence is enabled
    (FENCE_ENABLE 1); action none/warn -> FENCE_ACTION 0 (report), hold -> 4 (Brake),
    return -> 1 (RTL or Land), land -> 2; max_alt_m -> FENCE_ALT_MAX."""
    out = [("FENCE_ENABLE", 1.0)]
    for name, value in px4_params:
        if name == "GF_ACTION":
            act = {0: 0, 1: 0, 2: 4, 3: 1, 5: 2}.get(int(value))
            if act is None:
                raise _err(src, "fence.action", "ArduCopter has no 'terminate' fence action")
            out.append(("FENCE_ACTION", float(act)))
        elif name == "GF_MAX_VER_DIST":
            out.append(("FENCE_ALT_MAX", max(10.0, float(value))))
    return tuple(out)


def _fence(src, d, origin, base_dir, specs):
    from .px4 import FenceZone

    d = _table(src, d, "fence", {"file", "polygon_enu_m", "max_alt_m", "action"})
    params = []
    if "action" in d:
        if d["action"] not in GF_ACTIONS:
            raise _err(src, "fence.action", f"must be one of {', '.join(GF_ACTIONS)}, got "
                       f"{d['action']!r}")
        params.append(("GF_ACTION", float(GF_ACTIONS[d["action"]])))
    if "max_alt_m" in d:
        params.append(("GF_MAX_VER_DIST", _num(src, "fence.max_alt_m", d["max_alt_m"], 1.0,
                                               10000.0)))
    polys: list = []
    circles: list = []  # (inclusion, cx, cy, r)
    if ("file" in d) == ("polygon_enu_m" in d):
        raise _err(src, "fence", "give exactly one of file = '...' or polygon_enu_m = [...]")
    if "file" in d:
        if not isinstance(d["file"], str):
            raise _err(src, "fence.file", "must be a path string")
        from aircap.safety import fence_io

        fp = Path(d["file"])
        if not fp.is_absolute() and base_dir is not None:
            fp = base_dir / fp
        try:
            g = fence_io.load_fence(fp, origin=origin, min_alt_m=0.0,
                                    max_alt_m=float(d.get("max_alt_m", 120.0)))
        except ValueError as e:
            raise _err(src, "fence.file", f"{e}") from e
        polys += [(True, p) for p in g.inclusion_polygons]
        polys += [(False, p) for p in g.exclusion_polygons]
        circles += [(True, *c) for c in g.inclusion_circles]
        circles += [(False, *c) for c in g.exclusion_circles]
    else:
        pts = d["polygon_enu_m"]
        if not (isinstance(pts, list) and len(pts) >= 3):
            raise _err(src, "fence.polygon_enu_m", "needs at least 3 [x, y] vertices")
        polys.append((True, tuple(_vec(src, f"fence.polygon_enu_m[{i}]", v, 2)
                                  for i, v in enumerate(pts))))
    zones = [FenceZone(inclusion=inc, polygon_en_m=tuple(tuple(map(float, v)) for v in p))
             for inc, p in polys]
    zones += [FenceZone(inclusion=inc, center_en_m=(cx, cy), radius_m=r)
              for inc, cx, cy, r in circles]
    for i, s in enumerate(specs):
        e, n, _ = s.spawn_enu_m
        inc = [z for z in zones if z.inclusion]
        inside = (not inc or any(z.contains(e, n) for z in inc)) and not any(
            z.contains(e, n) for z in zones if not z.inclusion)
        if not inside:
            raise _err(src, f"vehicle[{i}].spawn_enu_m",
                       f"spawn ({e}, {n}) is outside the fence; move it or the fence")
    return tuple(zones), tuple(params)
