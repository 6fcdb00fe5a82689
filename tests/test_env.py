"""VectorEnv: shapes, episodes, switches, and safety of shielded rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from airspace import EnvConfig, VectorEnv
from airspace.geometry import intersection_volume
from airspace.params import ACTIONS


def rollout(env: VectorEnv, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        yield env.step(rng.integers(0, 7, size=(env.num_envs, env.num_uavs)))


@pytest.mark.parametrize("spec,size", [("paper-24", 24), ("pharos-v1", 37)])
def test_reset_and_step_shapes(spec, size):
    env = VectorEnv(EnvConfig(num_envs=3, num_uavs=5, obs_spec=spec))
    obs, state, mask = env.reset(seed=1)
    assert obs.shape == (3, 5, size) and obs.dtype == np.float32
    assert state.shape == (3, 6 + 5 * size)
    assert mask.shape == (3, 5, 7) and mask[..., 0].all()
    r = env.step(np.zeros((3, 5), dtype=int))
    assert r.obs.shape == obs.shape and r.reward.total.shape == (3,)
    assert r.arrivals.shape == (3, 5) and r.truncated.shape == (3,)
    for part in ("collision", "fear", "arrival", "progress"):
        assert getattr(r.reward, part).shape == (3,)
    np.testing.assert_allclose(
        r.reward.total, r.reward.collision + r.reward.fear + r.reward.arrival + r.reward.progress
    )


def test_seeded_reset_is_reproducible():
    a, b = (VectorEnv(EnvConfig(num_envs=2, num_uavs=4)) for _ in range(2))
    oa, _, _ = a.reset(seed=7)
    ob, _, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    for ra, rb in zip(rollout(a, 30), rollout(b, 30), strict=True):
        np.testing.assert_array_equal(ra.obs, rb.obs)
        np.testing.assert_array_equal(ra.reward.total, rb.reward.total)


def test_shielded_rollout_has_no_executed_conflicts_and_leases_are_disjoint():
    env = VectorEnv(EnvConfig(num_envs=8, num_uavs=20))
    env.reset(seed=3)
    proposed = 0
    for r in rollout(env, 60):
        assert r.executed.total().sum() == 0
        proposed += r.proposed.total().sum()
        lo, hi = r.lease_min, r.lease_max
        vol = intersection_volume(lo[:, :, None], hi[:, :, None], lo[:, None], hi[:, None])
        vol[:, np.arange(20), np.arange(20)] = 0
        assert vol.max() == 0
    assert proposed > 0, "random actions should propose conflicts for the shield to stop"


def test_unshielded_rollout_reports_and_penalises_conflicts():
    env = VectorEnv(EnvConfig(num_envs=8, num_uavs=20, shield=False))
    env.reset(seed=3)
    executed = collision = 0.0
    for r in rollout(env, 60):
        executed += r.executed.total().sum()
        collision += r.reward.collision.sum()
        assert r.executed.out_of_world.sum() == 0, "the world box is physical even without the shield"
    assert executed > 0 and collision < 0


def test_truncation_at_max_steps_and_autoreset():
    env = VectorEnv(EnvConfig(num_envs=2, num_uavs=3, max_steps=200))
    env.reset(seed=0)
    results = list(rollout(env, 200))
    assert not any(r.truncated.any() for r in results[:-1])
    last = results[-1]
    assert last.truncated.all() and last.final_obs is not None and last.final_state is not None
    assert env.t == 0


def test_arrival_gives_a_new_destination_and_bonus():
    env = VectorEnv(EnvConfig(num_envs=1, num_uavs=1, humans=False, buildings=False))
    env.reset(seed=0)
    # put the destination one cell ahead and step onto it
    env.dest_cells = env.cells + np.array([1, 0, 0]) if env.cells[0, 0, 0] < 29 else env.cells - [1, 0, 0]
    action = 1 if env.dest_cells[0, 0, 0] > env.cells[0, 0, 0] else 2
    env._obs = env._observe()
    r = env.step(np.array([[action]]))
    assert r.arrivals[0, 0]
    assert r.reward.arrival[0] == pytest.approx(env.params.alpha_l)
    assert r.reward.progress[0] == pytest.approx(1.0)
    assert not np.array_equal(env.dest_cells[0, 0], env.cells[0, 0]), "a new destination is never here"
    world = env.world.worlds[0]
    assert np.isin(world.key(env.dest_cells[0]), world.destination_keys).all()
    assert env.mission_age[0, 0] == 0


def test_switches_humans_and_buildings_off():
    env = VectorEnv(EnvConfig(num_envs=2, num_uavs=5, humans=False, buildings=False))
    obs, _, mask = env.reset(seed=0)
    assert env.human_pos.shape == (2, 0, 2)
    assert all(len(w.buildings) == 0 for w in env.world.worlds)
    for r in rollout(env, 20):
        assert r.reward.fear.sum() == 0


def test_moves_follow_the_executed_actions():
    env = VectorEnv(EnvConfig(num_envs=4, num_uavs=6))
    env.reset(seed=5)
    before = env.cells.copy()
    r = env.step(np.random.default_rng(0).integers(0, 7, size=(4, 6)))
    np.testing.assert_array_equal(env.cells, before + ACTIONS[r.actions])


def test_bad_actions_are_refused():
    env = VectorEnv(EnvConfig(num_envs=2, num_uavs=3))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 3), dtype=int))
    with pytest.raises(ValueError, match="0..6"):
        env.step(np.full((2, 3), 7))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((2, 3, 7), np.nan))


def test_city_layout_runs():
    env = VectorEnv(
        EnvConfig(
            num_envs=1,
            num_uavs=200,
            num_humans=200,
            layout="city",
            size=(120, 120, 40),
            fleet_size=10,
            layouts=1,
        )
    )
    obs, _, _ = env.reset(seed=0)
    assert obs.shape == (1, 200, 37)
    for r in rollout(env, 5):
        assert r.executed.total().sum() == 0


def test_reset_from_a_scenario_starts_every_env_there():
    from airspace.scenario import paper_scenario

    scenario = paper_scenario(10, seed=4)
    env = VectorEnv(EnvConfig(num_envs=3, num_uavs=10))
    env.reset(seed=1, scenario=scenario)
    want = np.array([u.position for u in scenario.uavs])
    for e in range(3):
        np.testing.assert_allclose(env.positions[e], want)
        np.testing.assert_allclose(env.destinations[e], [u.destination for u in scenario.uavs])
        np.testing.assert_allclose(env.human_pos[e], [h.position for h in scenario.humans])
    np.testing.assert_array_equal(env.world.worlds[0].buildings, scenario.to_world().buildings)
    for r in rollout(env, 10):
        assert r.executed.total().sum() == 0
    with pytest.raises(ValueError, match="UAVs"):
        VectorEnv(EnvConfig(num_envs=1, num_uavs=5)).reset(scenario=scenario)


def _reserved_reference(env: VectorEnv) -> np.ndarray:
    """Slow reference of the service's rule: a move whose target lies in another UAV's last
    lease (from the cell it came from to the one it is in) is reserved."""
    E, N = env.num_envs, env.num_uavs
    out = np.zeros((E, N, 7), dtype=bool)
    for e in range(E):
        for i in range(N):
            for a in range(1, 7):
                t = env.cells[e, i] + ACTIONS[a]
                for j in range(N):
                    lo, hi = env._lease_lo[e, j], env._lease_hi[e, j]
                    if j != i and np.all(t >= lo) and np.all(t < hi):
                        out[e, i, a] = True
    return out


def test_training_masks_moves_into_cells_reserved_by_the_last_leases_as_the_service_does():
    """Train = serve: VectorEnv holds each UAV's last lease one more step, as the service holds a
    lease for its validity, and masks moves into another's; the mask is what the observation shows
    (its columns are written by airspace.observation alone) and what the shield obeys."""
    env = VectorEnv(EnvConfig(num_envs=4, num_uavs=12, size=(12, 12, 6), num_buildings=2))
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    seen = 0
    reserved = _reserved_reference(env)
    for _ in range(40):
        r = env.step(rng.integers(0, 7, size=(4, 12)))  # random wishes: many into reserved cells
        executed = np.take_along_axis(reserved, r.actions[..., None], -1)[..., 0]
        assert not executed.any(), "the shield let a UAV into another's last lease"
        if r.truncated.any():
            break
        reserved = _reserved_reference(env)
        seen += int(reserved.sum())
        assert not (r.action_mask & reserved).any()
        np.testing.assert_array_equal(r.obs[..., 30:37], r.action_mask)
    assert seen > 0
