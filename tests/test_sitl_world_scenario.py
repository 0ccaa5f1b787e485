"""Scenario TOML: the shipped examples load; every mistake names its field."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from aircap.sim_sitl import cmd_sitl
from aircap.sim_sitl.scenario import ScenarioError, load_scenario, parse_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


@pytest.mark.parametrize("name", ["scenario_basic.toml", "scenario_faults.toml",
                                  "scenario_tello.toml"])
def test_examples_load(name):
    sc = load_scenario(EXAMPLES / name)
    assert sc.duration_s > 0 and sc.world.vehicles


def test_faults_example_values():
    sc = load_scenario(EXAMPLES / "scenario_faults.toml")
    w = sc.world
    assert [v.kind for v in w.vehicles] == ["px4", "px4", "tello"]
    assert w.vehicles[1].battery.capacity_mah == 600.0
    assert w.vehicles[0].yaw_rad == pytest.approx(math.pi / 2)
    assert w.link.loss_pct == 5.0 and w.link.drop_windows == ((60.0, 62.5),)
    assert w.gps.dropout_windows == ((120.0, 130.0),)
    assert w.wind.mean_enu_m_s == (3.0, 1.0, 0.0)
    assert dict(w.px4_params) == {"GF_ACTION": 5.0, "GF_MAX_VER_DIST": 20.0}
    inc = [z for z in w.fence_zones if z.inclusion]
    exc = [z for z in w.fence_zones if not z.inclusion]
    assert len(inc) == 1 and len(exc) == 2  # field; shed and tree (fence.toml)
    assert w.seed == 7 and w.person_seed == 3


def base():
    return {"scenario": {"duration_s": 10.0}, "vehicle": [{"kind": "px4"}]}


@pytest.mark.parametrize("patch, field", [
    ({"scenario": {"duration": 3}}, "scenario: unknown key(s) duration"),
    ({"scenario": {"duration_s": -1}}, "scenario.duration_s"),
    ({"scenario": {"dynamics": "ode"}}, "scenario.dynamics"),
    ({"vehicle": [{"kind": "plane"}]}, "vehicle[0].kind"),
    ({"vehicle": [{"spawn_enu_m": [0, 0]}]}, "vehicle[0].spawn_enu_m"),
    ({"vehicle": [{"spawn_enu_m": [0, 0, "x"]}]}, "vehicle[0].spawn_enu_m[2]"),
    ({"vehicle": [{"battery": {"capacity_mah": 0}}]}, "vehicle[0].battery.capacity_mah"),
    ({"vehicle": [{"battery": {"volts": 3}}]}, "vehicle[0].battery: unknown key(s) volts"),
    ({"vehicle": [{"kind": "tello", "bind_ip": "10.0.0.2"}]}, "vehicle[0].bind_ip"),
    ({"faults": {"link": {"loss_pct": 101}}}, "faults.link.loss_pct"),
    ({"faults": {"link": {"drop_windows": [[5, 2]]}}}, "faults.link.drop_windows[0]"),
    ({"faults": {"gps": {"dropout_windows": "soon"}}}, "faults.gps.dropout_windows"),
    ({"faults": {"wind": {"mean_enu_m_s": [1, 2]}}}, "faults.wind.mean_enu_m_s"),
    ({"faults": {"rain": {}}}, "faults: unknown key(s) rain"),
    ({"fence": {"polygon_enu_m": [[0, 0], [1, 0]]}}, "fence.polygon_enu_m"),
    ({"fence": {"polygon_enu_m": [[10, 10], [20, 10], [20, 20]]}}, "vehicle[0].spawn_enu_m"),
    ({"fence": {"action": "explode", "polygon_enu_m": [[-5, -5], [5, -5], [5, 5]]}},
     "fence.action"),
    ({"fence": {"max_alt_m": 10}}, "fence: give exactly one"),
    ({"endpoints": {"mocap": "8.8.8.8:14600"}}, "endpoints.mocap"),
    ({"person": {"static": "yes"}}, "person.static"),
    ({"bogus": 1}, "top level: unknown key(s) bogus"),
])
def test_errors_name_the_field(patch, field):
    d = base()
    for k, v in patch.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    with pytest.raises(ScenarioError) as e:
        parse_scenario(d, "s.toml")
    assert field in str(e.value) and str(e.value).startswith("s.toml: ")


def test_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    f = tmp_path / "f.toml"
    f.write_text('[scenario]\nduration_s = 5\n[fence]\nfile = "nope.plan"\n')
    with pytest.raises(ScenarioError, match="fence.file"):
        load_scenario(f)


def _args(**kw):
    ns = argparse.Namespace(vehicles=None, tello=None, scenario=None, speed=1.0, duration=None,
                            dynamics=None, seed=None, person_seed=None, mocap=None)
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


def test_command_line_builds_world_config():
    cfg, dur = cmd_sitl.build_world_config(_args(vehicles=3, tello=2, dynamics="kinematic",
                                                 duration=5.0, mocap="127.0.0.1:15000"))
    assert cfg.num_px4 == 3 and cfg.num_tello == 2 and dur == 5.0
    assert cfg.dynamics == "kinematic" and cfg.mocap_addr == ("127.0.0.1", 15000)
    spawns = [v.spawn_enu_m for v in cfg.vehicles[:3]]
    assert all(abs(math.hypot(x, y) - 8.0) < 1e-3 for x, y, _ in spawns)
    cfg, dur = cmd_sitl.build_world_config(_args(scenario=str(EXAMPLES / "scenario_basic.toml")))
    assert dur == 300.0 and cfg.num_px4 == 2
    for bad in (_args(vehicles=-1), _args(speed=-1.0), _args(duration=0.0),
                _args(mocap="nohost")):
        with pytest.raises(ValueError):
            cmd_sitl.build_world_config(bad)


def test_run_reports_a_bad_scenario(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("[scenario]\nduration_s = 'long'\n")
    assert cmd_sitl.run(_args(scenario=str(f))) == 2
    assert "scenario.duration_s" in capsys.readouterr().err


def test_faults_scenario_applied_to_the_world():
    import dataclasses

    from aircap.sim_sitl.world import SitlWorld

    sc = load_scenario(EXAMPLES / "scenario_faults.toml")
    w = SitlWorld(dataclasses.replace(sc.world, dynamics="kinematic"))
    assert len(w.px4) == 2 and len(w.tellos) == 1
    assert w.endpoints[("tello", 0)] == ("127.0.0.2", 8889)
    for core in w.px4:
        assert len(core.fence) == 3 and core.params["GF_ACTION"] == 5.0
    assert w.models[1].battery.cfg.capacity_mah == 600.0
    w.step_until(60.5)  # inside the link drop window [60, 62.5)
    w.drain_outbox()
    n_sent = w._ep[("px4", 0)].tx.counters["dropped_window"]
    w.step_until(62.0)
    assert w._ep[("px4", 0)].tx.counters["dropped_window"] > n_sent
    assert not [k for k, _, _ in w.drain_outbox() if k == ("px4", 0)]
    assert w.models[0].state.extra["gps_fix"] is True
