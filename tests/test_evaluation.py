"""Evaluation: trajectory round-trip, valid leases for every controller, metrics of a hand-computed
case, A-star planning, and the CLI with tiny budgets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from airspace import ACTIONS
from airspace.generate import paper_world
from airspace.scenario import Scenario, generate_scenario, save_scenario
from evaluation.cli import evaluate_app
from evaluation.controllers import CONTROLLERS, ControllerSpec, make_controller
from evaluation.runner import run
from evaluation.trajectory import (
    HumanState,
    Step,
    TrajectoryError,
    TrajectoryWriter,
    UavState,
    read_trajectory,
)


@pytest.fixture(scope="module")
def tiny() -> Scenario:
    return generate_scenario(paper_world(3, num_buildings=3, size=(10, 10, 5)), 4, 3, seed=5, steps=15)


def test_trajectory_round_trips(tmp_path):
    steps = [
        Step(
            t=t,
            uavs=[
                UavState(
                    "a",
                    [0.5, 0.5, 0.5],
                    [0.0, 0.0, 0.0],
                    [3.5, 0.5, 0.5],
                    1,
                    {"min": [0.0, 0.0, 0.0], "max": [2.0, 1.0, 1.0]},
                ),
            ],
            humans=[HumanState("h", [1.25, 2.0], [0.5, -1.0])],
            arrivals=["a"] if t else [],
            step_ms=0.125,
        )
        for t in range(3)
    ]
    path = tmp_path / "t.jsonl"
    with TrajectoryWriter(path, scenario="s.json", controller="pharos", model="m.onnx") as w:
        for s in steps:
            w.write(s)
    header, back = read_trajectory(path)
    assert (header.format, header.scenario, header.controller, header.model) == (
        "pharos.trajectory/1",
        "s.json",
        "pharos",
        "m.onnx",
    )
    assert back == steps
    assert json.loads(path.read_text().splitlines()[0]) == {
        "format": "pharos.trajectory/1",
        "scenario": "s.json",
        "controller": "pharos",
        "model": "m.onnx",
    }


def test_trajectory_errors_name_the_line(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"format": "pharos.trajectory/1", "scenario": "", "controller": "x"}\n{"t": 0}\n')
    with pytest.raises(TrajectoryError, match=":2:"):
        read_trajectory(path)
    path.write_text('{"format": "other"}\n')
    with pytest.raises(TrajectoryError, match="expected 'pharos.trajectory/1'"):
        read_trajectory(path)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_yields_valid_leases(tiny, tmp_path, name):
    result = run(tiny, make_controller(name), out=tmp_path, scenario_name="tiny")
    header, steps = read_trajectory(tmp_path / "trajectory.jsonl")
    assert header.controller == name and len(steps) == tiny.steps
    lo, hi = np.array(tiny.world.min), np.array(tiny.world.max)
    for t, s in enumerate(steps):
        assert s.t == t and [u.id for u in s.uavs] == [u.id for u in tiny.uavs]
        for u in s.uavs:
            p, nxt = np.array(u.position), np.array(u.position) + ACTIONS[u.action]
            assert u.lease["min"] == (np.minimum(p, nxt) - 0.5).tolist()
            assert u.lease["max"] == (np.maximum(p, nxt) + 0.5).tolist()
            assert np.all(np.array(u.lease["min"]) >= lo) and np.all(np.array(u.lease["max"]) <= hi)
        if t + 1 < len(steps):  # a UAV moves to the far end of its lease
            for u, v in zip(s.uavs, steps[t + 1].uavs, strict=True):
                assert v.position == (np.array(u.position) + ACTIONS[u.action]).tolist()
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m == result.metrics and m["executed"]["out_of_world"] == 0
    if name == "pharos":  # shielded: no executed conflict of any kind
        assert m["executed"]["total"] == 0 and m["shielded"]


def test_metrics_equal_a_hand_computed_three_uav_case():
    # no buildings; one standing human at (5.5, 0.5); A flies +x towards it, B hovers, C flies -y
    scenario = Scenario.model_validate(
        {
            "format": "pharos.scenario/1",
            "world": {"min": [0, 0, 0], "max": [8, 8, 4], "cell": 1},
            "buildings": [],
            "uavs": [
                {"id": "A", "position": [0.5, 0.5, 1.5], "destination": [3.5, 0.5, 1.5]},
                {"id": "B", "position": [0.5, 3.5, 0.5], "destination": [6.5, 6.5, 0.5]},
                {"id": "C", "position": [7.5, 7.5, 3.5], "destination": [7.5, 4.5, 3.5]},
            ],
            "humans": [{"id": "h", "position": [5.5, 0.5], "velocity": [0, 0]}],
            "steps": 3,
            "dt": 0.1,
            "seed": 0,
        }
    )
    scripted = np.array([[1, 0, 4]])  # +x, hover, -y

    def control(obs, mask, env):
        return env.preferences_from_actions(scripted)

    m = run(scenario, ControllerSpec("script", control, shielded=False)).metrics
    # P^f for a standing human: (1 − 0)·cos φ/d = (UAV→human)·v̂ / d²
    fear = [4 / 16.04, 3 / 9.04, 2 / 4.04 + 4 / 23.24]  # A each step; C only at the last (d < 5)
    reward = [2 - 2.5 * fear[0], 2 - 2.5 * fear[1], 2 + 2 * 3 - 2.5 * fear[2]]
    assert m["hf"] == pytest.approx(25 * np.mean(fear))
    assert m["reward_per_step"]["total"] == pytest.approx(np.mean(reward))
    assert m["reward_per_step"]["fear"] == pytest.approx(-2.5 * np.mean(fear))
    assert m["reward_per_step"]["arrival"] == pytest.approx(2.0)
    assert m["reward_per_step"]["collision"] == 0.0
    assert m["spatial_entropy"] == pytest.approx(2 * math.log(3))
    assert m["spatial_entropy_normalised"] == pytest.approx(5 / 3 * math.log(3))
    assert (m["arrivals"], m["progress_m"]) == (2, pytest.approx(6.0))
    assert m["executed"]["total"] == 0 and m["proposed"]["total"] == 0


def test_astar_goes_around_a_wall_and_arrives():
    scenario = Scenario.model_validate(
        {
            "format": "pharos.scenario/1",
            "world": {"min": [0, 0, 0], "max": [7, 5, 3], "cell": 1},
            "buildings": [{"id": "wall", "min": [3, 0, 0], "max": [4, 4, 3]}],
            "uavs": [{"id": "A", "position": [0.5, 0.5, 0.5], "destination": [6.5, 0.5, 0.5]}],
            "humans": [],
            "steps": 14,
            "dt": 0.1,
            "seed": 0,
        }
    )
    m = run(scenario, make_controller("astar")).metrics
    # shortest path: up the y axis past the wall's end (y = 4), across, and back: 6 + 2·4 = 14 moves
    assert m["arrivals"] == 1 and m["executed"]["building"] == 0


def test_cli_single_run_and_paper(tiny, tmp_path):
    path = tmp_path / "tiny.json"
    save_scenario(tiny, path)
    r = CliRunner().invoke(
        evaluate_app,
        ["--scenario", str(path), "--controller", "greedy", "--steps", "4", "--out", str(tmp_path / "a")],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["steps"] == 4
    r = CliRunner().invoke(evaluate_app, ["--scenario", str(path), "--controller", "nope", "--out", "x"])
    assert r.exit_code != 0 and "unknown controller" in r.output
    r = CliRunner().invoke(
        evaluate_app,
        [
            "paper",
            "--out",
            str(tmp_path / "p"),
            "--fleets",
            "3",
            "--seeds",
            "1",
            "--steps",
            "4",
            "--controllers",
            "pharos,greedy",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "| Pharos | h.f. |" in (tmp_path / "p" / "table.md").read_text()
    for name in ("table.csv", "runs.json", "reward.png", "fear_entropy.png", "hf_arrivals.png"):
        assert (tmp_path / "p" / name).exists()
    # development seeds instead of the held-out ones; the held-out ones are refused there
    args = ["paper", "--fleets", "3", "--steps", "2", "--controllers", "greedy"]
    r = CliRunner().invoke(evaluate_app, [*args, "--out", str(tmp_path / "d"), "--scenario-seeds", "17"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "d" / "runs.json").read_text())[0]["seed"] == 17
    r = CliRunner().invoke(evaluate_app, [*args, "--out", str(tmp_path / "e"), "--scenario-seeds", "900001"])
    assert r.exit_code != 0 and "held-out" in r.output


def test_controller_options_parse_and_unknown_ones_are_refused():
    spec = make_controller("pibt-high:fear=1:fear_cap=0.5")
    assert spec.name == "pibt-high:fear=1:fear_cap=0.5" and not spec.shielded
    assert make_controller("pharos:fear=3").shielded
    assert make_controller("pharos:route=5:sharp=3:temper=0.5:age=2:rebuild=4").shielded
    assert make_controller("route:route=5").shielded and not make_controller("pibt:fear_edges=3").shielded
    bad_ones = (
        "pibt:nope=1",
        "pibt:high",
        "greedy:fear=1",
        "pharos:high=1",
        "pharos:fear=1:route=3",
        "route:temper=1",
    )
    for bad in bad_ones:
        with pytest.raises(ValueError):
            make_controller(bad)


def test_pharos_flies_under_the_routes_and_route_0_is_the_policy_alone(tiny):
    """``pharos`` is what the service runs (routes on): its flight differs from the policy
    alone's and keeps every lease valid."""
    alone = run(tiny, make_controller("pharos:route=0")).metrics
    routed = run(tiny, make_controller("pharos")).metrics
    assert routed["executed"]["total"] == 0 and alone["executed"]["total"] == 0
    assert (routed["hf"], routed["arrivals"]) != (alone["hf"], alone["arrivals"])


def test_ipopt_rounds_to_the_nearest_feasible_action():
    from evaluation.ipopt import round_moves

    moves = np.array([[0.1, -0.2, 0.3], [0.9, 0.2, 0.0], [0.2, -0.7, 0.6], [0.9, 0.0, 0.0]])
    mask = np.ones((4, 7), dtype=bool)
    mask[3, 1] = False  # +x into a wall: the next nearest is hover
    assert round_moves(moves, mask).tolist() == [0, 1, 4, 0]


def test_cli_scale_run_writes_the_metrics(tmp_path):
    args = [
        "scale",
        "--out",
        str(tmp_path),
        "--uavs",
        "6",
        "--humans",
        "4",
        "--steps",
        "3",
        "--controllers",
        "pharos,hover",
        "--trajectory",
    ]
    r = CliRunner().invoke(evaluate_app, args)
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "pharos" / "metrics.json").read_text())
    assert (m["uavs"], m["humans"], m["steps"], m["executed"]["total"]) == (6, 4, 3, 0)
    _, steps = read_trajectory(tmp_path / "pharos" / "trajectory.jsonl")
    assert len(steps) == 3 and "| arrivals |" in (tmp_path / "scale.md").read_text()


def test_compare_calls_worse_only_what_its_interval_puts_on_the_worse_side():
    from evaluation.compare import verdicts

    rng = np.random.default_rng(0)
    base = {"hf": rng.uniform(0.2, 0.4, 200), "arrivals": rng.uniform(60, 90, 200)}
    noise = {k: rng.normal(0, 0.01 * v.mean(), 200) for k, v in base.items()}
    cases = {  # other model: (h.f., arrivals) → expected verdicts (lower h.f. is better)
        "same": (base["hf"] + noise["hf"], base["arrivals"] + noise["arrivals"], "not significant"),
        "worse": (base["hf"] + 0.05, base["arrivals"] - 5, "worse"),
        "better": (base["hf"] - 0.05, base["arrivals"] + 5, "better"),
    }
    zeros = [0.0] * 200

    def values(hf, arrivals):
        return {"10": {"hf": list(hf), "arrivals": list(arrivals), "spatial_entropy": zeros, "reward": zeros,
                       "proposed": zeros, "executed": zeros}}  # fmt: skip

    result = {
        "models": ["base", *cases],
        "fleets": [10],
        "values": {"base": values(base["hf"], base["arrivals"])},
    }
    result["values"].update({name: values(hf, arr) for name, (hf, arr, _) in cases.items()})
    got = {(v["model"], v["metric"]): v["verdict"] for v in verdicts(result)}
    for name, (*_, expected) in cases.items():
        assert got[(name, "h.f.")] == got[(name, "arrivals")] == expected, (name, got)
        assert got[(name, "executed conflicts")] == "not significant"


def test_cli_compare_runs_two_models_on_the_same_scenarios(tmp_path):
    import shutil

    from airspace.policy import card_path
    from service.settings import DEFAULT_MODEL

    copy = tmp_path / "copy.onnx"  # the same model under another name: an A/A comparison
    shutil.copy(DEFAULT_MODEL, copy)
    shutil.copy(card_path(DEFAULT_MODEL), card_path(copy))
    args = ["compare", "--models", f"{DEFAULT_MODEL},{copy}", "--scenarios", "2", "--fleets", "10",
            "--steps", "20", "--out", str(tmp_path)]  # fmt: skip
    r = CliRunner().invoke(evaluate_app, args)
    assert r.exit_code == 0, r.output
    result = json.loads((tmp_path / "compare.json").read_text())
    a, b = result["values"].values()
    assert a == b  # the same policy on the same scenarios: the same numbers (deterministic)
    assert result["seeds"] == [900_001, 900_002]
    assert "worse" not in (tmp_path / "compare.md").read_text()
    r = CliRunner().invoke(evaluate_app, ["compare", "--models", str(DEFAULT_MODEL), "--out", str(tmp_path)])
    assert r.exit_code != 0 and "at least two models" in r.output


def test_altitude_profile_shares_sum_to_one():
    from evaluation.altitude import altitude_profile

    p = altitude_profile("pibt-high", uavs=3, seeds=(17,), steps=20)
    assert len(p["fear"]) == len(p["steps"]) == 10
    assert abs(p["steps"].sum() - 1) < 1e-9 and abs(p["fear"].sum() - 1) < 1e-9
    assert 0 <= float(p["horizontal"]) <= 1
