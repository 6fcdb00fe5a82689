"""PIBT and pibt-fear: a head-on corridor swap, a wall, a crowd of 200 UAVs that never shares a
cell nor enters another's lease, and fear-aware ranking beside a human."""

from __future__ import annotations

import numpy as np
import pytest

from airspace import ACTIONS, HOVER, World
from airspace.fear import fear
from airspace.scenario import Scenario, generate_scenario
from evaluation import pibt
from evaluation.controllers import make_controller
from evaluation.runner import make_env, run


def _scenario(size, buildings, uavs, humans=(), steps=40) -> Scenario:
    return Scenario.model_validate(
        {
            "format": "pharos.scenario/1",
            "world": {"min": [0, 0, 0], "max": list(size), "cell": 1},
            "buildings": [{"id": f"b{i}", "min": lo, "max": hi} for i, (lo, hi) in enumerate(buildings)],
            "uavs": [{"id": f"u{i}", "position": p, "destination": d} for i, (p, d) in enumerate(uavs)],
            "humans": [{"id": f"h{i}", "position": p, "velocity": v} for i, (p, v) in enumerate(humans)],
            "steps": steps,
            "dt": 0.1,
            "seed": 0,
        }
    )


def _first_arrivals(scenario: Scenario, name: str) -> list[int | None]:
    """Step at which each UAV first reaches its destination (None: never), checking that no
    executed lease meets another, a building or the world's outside."""
    spec = make_controller(name)
    env = make_env(scenario, spec, scenario.steps)
    obs, _, mask = env.reset(scenario=scenario)
    first: list[int | None] = [None] * env.num_uavs
    for t in range(scenario.steps):
        r = env.step(spec.control(obs, mask, env))
        obs, mask = r.obs, r.action_mask
        assert r.executed.total()[0] == 0
        for u in np.flatnonzero(r.arrivals[0]):
            first[u] = t + 1 if first[u] is None else first[u]
    return first


def test_head_on_in_a_one_cell_corridor_both_get_through():
    # rooms at both ends of a 5-cell corridor (y = 2, x = 3…7) with a pocket at x = 5, y = 3…4;
    # A and B start in opposite rooms, each flying to the other's start: 8 moves each
    walls = [([3, 0, 0], [8, 2, 1]), ([3, 3, 0], [5, 5, 1]), ([6, 3, 0], [8, 5, 1])]
    a, b = [1.5, 2.5, 0.5], [9.5, 2.5, 0.5]
    first = _first_arrivals(_scenario((11, 5, 1), walls, [(a, b), (b, a)], steps=40), "pibt")
    assert all(t is not None and t <= 30 for t in first), first


@pytest.mark.parametrize("exact", [True, False], ids=["bfs", "manhattan+lrta"])
def test_goes_around_a_wall(monkeypatch, exact):
    if not exact:  # the large-world distance: Manhattan, learning its way out of the dead end
        monkeypatch.setattr(pibt, "EXACT_DISTANCE_LIMIT", 0)
    wall = [([3, 0, 0], [4, 4, 3])]
    scenario = _scenario((7, 5, 3), wall, [([0.5, 0.5, 0.5], [6.5, 0.5, 0.5])], steps=120)
    (t,) = _first_arrivals(scenario, "pibt")
    # shortest: up the y axis past the wall's end (y = 4), across, and back: 6 + 2·4 = 14 moves;
    # LRTA* first fills the dead end before the wall (3 × 4 × 3 cells), one cell's value a step
    assert t == 14 if exact else t is not None and t <= 120


def test_a_crowd_of_200_never_shares_a_cell_nor_enters_a_lease():
    world = World((0, 0, 0), (12, 12, 3), 1.0, np.array([[[3, 3, 0], [5, 5, 2]], [[8, 7, 0], [9, 10, 3]]]))
    scenario = generate_scenario(world, 200, 0, seed=3, steps=60)
    spec = make_controller("pibt")
    env = make_env(scenario, spec, scenario.steps)
    obs, _, mask = env.reset(scenario=scenario)
    w = env.world.worlds[0]
    previous = env.cells[0].copy()  # the cell each UAV came from (its last lease's other end)
    arrivals = 0
    for _ in range(scenario.steps):
        before = env.cells[0].copy()
        prefs = spec.control(obs, mask, env)
        r = env.step(prefs)
        obs, mask = r.obs, r.action_mask
        act = r.actions[0]
        assert np.array_equal(act, prefs[0].argmax(-1))  # the env executed what PIBT chose
        after = env.cells[0]
        assert len(np.unique(w.key(after))) == len(after)  # never two UAVs in one cell
        assert not w.blocked[w.key(after)].any()  # never into a building or out of the world
        held = {k: u for u, k in enumerate(w.key(before).tolist())}
        held_before = {k: u for u, k in enumerate(w.key(previous).tolist())}
        for u in np.flatnonzero(act != HOVER):
            k = int(w.key(after[u]))
            assert held.get(k, u) == u  # never into a cell another held at the step's start
            assert held_before.get(k, u) == u  # nor into the one another just left
        assert r.executed.total()[0] == 0
        arrivals += int(r.arrivals[0].sum())
        previous = before
    assert arrivals >= 50  # and the crowd gets somewhere


def test_pibt_fear_flies_with_less_fear_beside_a_human():
    # one UAV flies 11 m along x at 2.5 m; a human stands 1 m beside the straight path
    scenario = _scenario(
        (12, 7, 4),
        [],
        [([0.5, 3.5, 2.5], [11.5, 3.5, 2.5])],
        humans=[([6.5, 4.5], [0.0, 0.0])],
        steps=20,
    )
    plain, aware = (run(scenario, make_controller(n)).metrics for n in ("pibt", "pibt-fear"))
    assert plain["hf"] > 0 and aware["hf"] < plain["hf"]
    assert aware["arrivals"] == plain["arrivals"] == 1
    # and step by step: each move of pibt-fear scares no more than pibt's move from that state
    spec, ref = make_controller("pibt-fear"), make_controller("pibt")
    env = make_env(scenario, spec, scenario.steps)
    obs, _, mask = env.reset(scenario=scenario)
    for _ in range(12):
        chosen = spec.control(obs, mask, env)[0].argmax(-1)
        straight = ref.control(obs, mask, env)[0].argmax(-1)

        def scare(actions):
            move = ACTIONS[actions] * env.world.cell
            return fear(env.positions + move, move / env.params.dt, env.human_pos, env.human_vel)[0]

        assert np.all(scare(chosen) <= scare(straight) + 1e-12)
        r = env.step(env.preferences_from_actions(chosen[None]))
        obs, mask = r.obs, r.action_mask


@pytest.mark.parametrize(
    ("start", "goal"), [((0.5, 0.5, 0.5), (6.5, 0.5, 3.5)), ((0.5, 0.5, 3.5), (6.5, 0.5, 0.5))]
)
def test_pibt_high_climbs_first_and_descends_last_at_no_cost(start, goal):
    # 6 m along x and 3 m of height: pibt-high flies the horizontal leg at the higher end's
    # height, in as many moves as pibt
    scenario = _scenario((7, 1, 4), [], [(list(start), list(goal))], steps=12)
    spec = make_controller("pibt-high")
    env = make_env(scenario, spec, scenario.steps)
    obs, _, mask = env.reset(scenario=scenario)
    heights = []
    for _ in range(9):
        r = env.step(spec.control(obs, mask, env))
        obs, mask = r.obs, r.action_mask
        heights.append(int(env.cells[0, 0, 2]))
        if r.arrivals[0, 0]:
            break
    assert heights == ([1, 2, 3] + [3] * 6 if start[2] < goal[2] else [3] * 6 + [2, 1, 0])
    (t,) = _first_arrivals(scenario, "pibt")
    assert t == len(heights) == 9


def test_fear_field_routes_around_a_human():
    # the straight way passes 1 m beside a human; with the fear field the UAV keeps further away
    # (a weak field: as fast; a strong one: a detour of 6 moves for a third of the fear)
    scenario = _scenario(
        (12, 9, 3), [], [([0.5, 4.5, 1.5], [11.5, 4.5, 1.5])], humans=[([6.5, 5.5], [0.0, 0.0])], steps=30
    )
    names = ("pibt", "pibt:fear_field=1", "pibt:fear_field=5")
    assert [_first_arrivals(scenario, n)[0] for n in names] == [11, 11, 17]
    # each over its own trip
    plain, around = (
        run(scenario, make_controller(n), steps=t).metrics for n, t in ((names[0], 11), (names[2], 17))
    )
    assert around["hf"] < plain["hf"] / 2
