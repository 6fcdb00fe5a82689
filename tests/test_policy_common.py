"""Shared training pieces against slow references: GAE with truncation, running moments, the
per-slot actor routing, the shield's intervention penalty, CLI overrides, the baselines."""

from __future__ import annotations

import numpy as np
import pytest
import torch  # noqa: E402  (the train extra; a missing install must fail, not skip)
import typer

from airspace.controllers import greedy, hover_all  # noqa: E402
from policy_export.cli import apply_overrides  # noqa: E402
from policy_export.common import (  # noqa: E402
    Actor,
    AgentActors,
    Collector,
    EnvArgs,
    Normalizer,
    Rollout,
    advantages,
    sample,
)
from policy_export.evaluate import run_scenario  # noqa: E402
from policy_export.mappo import Args  # noqa: E402


class StateValue(torch.nn.Module):
    """V(s) = s[0]: makes GAE checkable by hand."""

    def forward(self, state):
        return state[..., 0]


def reference_gae(rewards, values, next_values, truncated, gamma, lam):
    T, E = rewards.shape
    adv = np.zeros((T, E))
    for e in range(E):
        running = 0.0
        for t in reversed(range(T)):
            if truncated[t, e]:
                running = 0.0  # nothing flows back across the episode boundary
            delta = rewards[t, e] + gamma * next_values[t, e] - values[t, e]
            running = delta + gamma * lam * running
            adv[t, e] = running
    return adv


def test_gae_bootstraps_truncated_episodes_from_their_final_state():
    rng = np.random.default_rng(0)
    T, E, S = 9, 3, 4
    state = torch.from_numpy(rng.normal(size=(T, E, S)).astype(np.float32))
    last = torch.from_numpy(rng.normal(size=(E, S)).astype(np.float32))
    final = torch.from_numpy(rng.normal(size=(E, S)).astype(np.float32))
    truncated = torch.zeros((T, E), dtype=torch.bool)
    truncated[4] = True
    rewards = torch.from_numpy(rng.normal(size=(T, E)).astype(np.float32))
    ro = Rollout(state, state, state, state, state, rewards, truncated, last, {4: final}, {})
    adv, returns = advantages(StateValue(), Normalizer(1), ro, gamma=0.9, lam=0.8)

    values = state[..., 0].numpy()
    next_values = np.concatenate([values[1:], last[None, :, 0].numpy()])
    next_values[4] = final[:, 0].numpy()  # V(s_T) of the truncated episode, not V of the new start
    want = reference_gae(rewards.numpy(), values, next_values, truncated.numpy(), 0.9, 0.8)
    np.testing.assert_allclose(adv.numpy(), want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(returns.numpy(), want + values, rtol=1e-4, atol=1e-5)


def test_normalizer_tracks_the_moments_of_everything_it_saw():
    rng = np.random.default_rng(1)
    norm = Normalizer(3)
    batches = [rng.normal(5.0, 2.0, size=(n, 3)) for n in (10, 1000, 37)]
    for b in batches:
        norm.update(torch.from_numpy(b))
    seen = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), seen.mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.var.numpy(), seen.var(0), rtol=1e-3)
    x = torch.from_numpy(seen[:5].astype(np.float32))
    np.testing.assert_allclose(norm.denormalize(norm(x)).numpy(), seen[:5], rtol=1e-4)


def test_agent_actors_route_each_row_by_its_id_feature():
    torch.manual_seed(0)
    actors = AgentActors(3, 8, 16, 1).eval()
    obs = torch.randn(12, 8)
    obs[:, 0] = torch.arange(12) % 3
    mask = torch.ones(12, 7, dtype=torch.bool)
    got = actors(obs, mask)
    for row in range(12):
        want = actors.actors[row % 3](obs[row : row + 1], mask[row : row + 1])[0]
        torch.testing.assert_close(got[row], want)


def test_sampling_never_picks_a_masked_action():
    mask = torch.rand(2000, 7) < 0.5
    mask[:, 0] = True  # hover is always feasible
    logits = Actor(5, 8, 1).logits(torch.randn(2000, 5), mask)
    actions, logp = sample(logits)
    assert torch.all(logits.gather(-1, actions[:, None]) > -1e8)
    assert torch.all(logp <= 0)


def test_collector_penalises_each_shield_intervention():
    env_args = EnvArgs(uavs=6, humans=4, envs=4, intervention_penalty=2.5)
    collector = Collector(env_args, seed=0)

    def everyone_up(obs, mask):  # ignores the mask: the shield has to step in at the ceiling
        E, N = obs.shape[:2]
        probs = torch.full((E, N, 7), 1 / 7)
        return torch.full((E, N), 5), torch.zeros(E, N), probs

    ro = collector.collect(40, everyone_up)
    s = ro.stats
    assert s["interventions"] > 0 and s["executed"] == 0
    assert ro.rewards.mean().item() == pytest.approx(s["reward"] - 2.5 * s["interventions"], rel=1e-4)


def test_overrides_reach_nested_settings_and_reject_unknown_keys():
    args = Args()
    apply_overrides(args, ["actor_lr=0.001", "env.intervention_penalty=3", "anneal_lr=false", "epochs=2"])
    assert (args.actor_lr, args.env.intervention_penalty) == (0.001, 3.0)
    assert (args.anneal_lr, args.epochs) == (False, 2)

    with pytest.raises(typer.BadParameter, match="unknown setting"):
        apply_overrides(args, ["learning_rate=1"])


@pytest.mark.parametrize("controller", [greedy, hover_all])
def test_baselines_run_the_evaluation_protocol_without_executed_conflicts(controller):
    m = run_scenario(controller, num_uavs=8, seed=3, replicas=2, spec="pharos-v1", fleet_size=8, steps=30)
    assert np.all(m["executed_conflicts"] == 0)
    if controller is greedy:
        assert np.all(m["reward_per_step"] > 0)
    else:
        assert np.all(m["arrivals"] == 0)
