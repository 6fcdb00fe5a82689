import warnings

import numpy as np
import pytest
from gymnasium.spaces import Box, Discrete
from pettingzoo.test import parallel_api_test, parallel_seed_test

from airspace.env import EnvConfig, VectorEnv
from airspace.pettingzoo_env import PharosParallelEnv
from airspace.scenario import paper_scenario

MAX_STEPS = 20


def make_env(**overrides) -> PharosParallelEnv:
    config = {"num_uavs": 6, "num_humans": 4, "layouts": 2, "max_steps": MAX_STEPS} | overrides
    return PharosParallelEnv(EnvConfig(**config))


@pytest.mark.parametrize("shield", [True, False])
def test_parallel_api(shield):
    env = make_env(shield=shield)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports API problems as warnings
        parallel_api_test(env, num_cycles=MAX_STEPS + 5)


def test_seed_determinism_checker():
    parallel_seed_test(make_env, num_cycles=MAX_STEPS)


def test_spaces_and_metadata():
    env = make_env(num_uavs=3)
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"]
    assert env.metadata == {"name": "pharos_v1", "render_modes": []} and env.render_mode is None
    space = env.observation_space("uav_1")
    assert isinstance(space, Box) and space.shape == (env.env.obs_size,) and space.dtype == np.float32
    assert env.action_space("uav_2") == Discrete(7)
    assert env.state_space.shape == (6 + 3 * env.env.obs_size,)
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents
    for agent in env.agents:
        assert space.contains(obs[agent])
        mask = infos[agent]["action_mask"]
        assert mask.dtype == np.int8 and mask.shape == (7,) and mask[0] == 1
    assert env.state_space.contains(env.state())
    with pytest.raises(ValueError, match="render_mode"):
        PharosParallelEnv(render_mode="human")


def rollout(env: PharosParallelEnv, seed: int, steps: int):
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 7, size=(steps, len(env.possible_agents)))
    history = [np.stack(list(obs.values()))]
    for t in range(steps):
        obs, rewards, *_ = env.step(dict(zip(env.agents, actions[t].tolist(), strict=True)))
        history.append(np.stack(list(obs.values())))
        history.append(np.array(list(rewards.values())))
    return history


def test_seeded_resets_are_reproducible():
    env = make_env()
    first = rollout(env, seed=11, steps=10)
    again = rollout(env, seed=11, steps=10)  # same env object, reset with the same seed
    fresh = rollout(make_env(), seed=11, steps=10)
    for a, b, c in zip(first, again, fresh, strict=True):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    other = rollout(env, seed=12, steps=10)
    assert not np.array_equal(first[0], other[0])


def test_episode_truncates_at_max_steps():
    env = make_env()
    env.reset(seed=1)
    for t in range(1, MAX_STEPS + 1):
        agents = list(env.agents)
        assert agents == env.possible_agents
        obs, rewards, terminations, truncations, infos = env.step(dict.fromkeys(agents, 0))
        assert set(obs) == set(rewards) == set(terminations) == set(truncations) == set(infos) == set(agents)
        assert not any(terminations.values())
        assert all(truncations.values()) == (t == MAX_STEPS) and len(set(truncations.values())) == 1
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_matches_the_vectorised_env():
    """Rewards are the team reward of the wrapped VectorEnv, shared by every agent; infos carry the
    executed action and the step's conflicts."""
    config = EnvConfig(num_envs=1, num_uavs=6, num_humans=4, layouts=2, max_steps=MAX_STEPS, autoreset=False)
    reference = VectorEnv(config)
    ref_obs, _, _ = reference.reset(seed=5)
    env = make_env()
    obs, _ = env.reset(seed=5)
    assert np.array_equal(np.stack(list(obs.values())), ref_obs[0])
    rng = np.random.default_rng(0)
    for _ in range(8):
        actions = rng.integers(0, 7, size=6)
        result = reference.step(actions[None])
        obs, rewards, _, _, infos = env.step(dict(zip(env.agents, actions.tolist(), strict=True)))
        assert np.array_equal(np.stack(list(obs.values())), result.obs[0])
        assert set(rewards.values()) == {float(result.reward.total[0])}
        assert [infos[a]["action"] for a in env.possible_agents] == result.actions[0].tolist()
        assert np.array_equal(env.state(), result.state[0])
        conflicts = infos["uav_0"]["conflicts"]
        assert conflicts["proposed"] == {k: int(v[0]) for k, v in result.proposed.as_dict().items()}
        # the shield's guarantee: no executed lease overlaps, meets a building or leaves the world
        executed = conflicts["executed"]
        assert executed["uav_overlap"] == executed["building"] == executed["out_of_world"] == 0


def test_bad_actions_are_refused():
    env = make_env(num_uavs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing"):
        env.step({"uav_0": 0})
    with pytest.raises(ValueError, match="unknown"):
        env.step({"uav_0": 0, "uav_1": 0, "uav_9": 0})
    with pytest.raises(ValueError, match="0..6"):
        env.step({"uav_0": 0, "uav_1": 7})


def test_fixed_world_from_a_scenario():
    world = paper_scenario(num_uavs=5, seed=4).to_world()
    env = PharosParallelEnv(EnvConfig(num_uavs=5, world=world, max_steps=MAX_STEPS))
    env.reset(seed=0)
    assert env.env.world.worlds[0] is world
    parallel_api_test(env, num_cycles=MAX_STEPS)
