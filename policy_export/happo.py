"""HAPPO (Kuba et al. 2022, heterogeneous-agent PPO) for the Pharos airspace: a separate actor per
UAV slot, updated one agent at a time in a random order; agent i's clipped surrogate weights the
team advantage by the correction factor M = Π over the agents updated before it of
π_new(a_j | o_j) / π_old(a_j | o_j). Same centralised critic, GAE, value normalisation, masking and
shielded rollouts as MAPPO (``common``). Reads top to bottom: Args, then ``train``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from .common import (
    AgentActors,
    Clock,
    Collector,
    Critic,
    EnvArgs,
    Normalizer,
    RunDir,
    advantages,
    agent_actors_policy,
    iteration_row,
    log_prob_entropy,
    progress_bar,
    sample,
    to_jsonable,
    update_critic,
)


@dataclass
class Args:
    env: EnvArgs = field(default_factory=EnvArgs)
    """The simulated setting."""
    total_steps: int = 5_000_000
    """Environment steps to train for, summed over the E envs (agent-steps = this × N)."""
    seed: int = 1
    """Seeds torch and the environments."""
    rollout_steps: int = 25
    """T: steps per env per iteration; each agent's batch holds T × E samples."""
    gamma: float = 0.95
    """Discount γ (Table 1)."""
    gae_lambda: float = 0.95
    """GAE λ."""
    actor_lr: float = 0.005
    """Learning rate of every agent's actor (Table 1)."""
    critic_lr: float = 0.002
    """Critic learning rate (Table 1)."""
    anneal_lr: bool = True
    """Decay the learning rates linearly to 0 over total_steps."""
    epochs: int = 5
    """Passes over each agent's batch."""
    minibatches: int = 2
    """Minibatches per pass."""
    clip: float = 0.2
    """Surrogate clip ς (Table 1)."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip per network."""
    hidden: int = 64
    """Width of the hidden layers (actors and critic)."""
    layers: int = 2
    """Hidden layers (actors and critic)."""
    threads: int = 1
    """torch intra-op threads; more only pays on an idle machine (the env runs on one core)."""
    checkpoint_every: int = 20
    """Iterations between checkpoints (one is always written at the end)."""


def train(
    args: Args, out: str | Path, resume: bool = False, command: str = "", progress: bool = True
) -> dict:
    """Train (or resume) a run in ``out``; returns the run's summary."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    run = RunDir(out, resume)
    env_steps, iteration, clock = 0, 0, Clock()
    checkpoint = run.load() if resume else None
    if checkpoint is not None:
        env_steps, iteration = checkpoint["env_steps"], checkpoint["iteration"]
        clock = Clock(checkpoint["wall_time_s"])
        torch.manual_seed(args.seed + iteration)
    collector = Collector(args.env, args.seed + iteration)
    env = collector.env
    E, N, D = env.num_envs, env.num_uavs, env.obs_size
    T = args.rollout_steps

    actors = AgentActors(N, D, args.hidden, args.layers)
    critic = Critic(env.state_size, args.hidden, args.layers)
    value_norm = Normalizer(1)
    actor_opts = [torch.optim.Adam(a.parameters(), lr=args.actor_lr, eps=1e-5) for a in actors.actors]
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, eps=1e-5)
    if checkpoint is not None:
        actors.load_state_dict(checkpoint["actor"])
        critic.load_state_dict(checkpoint["critic"])
        value_norm.load_state_dict(checkpoint["value_norm"])
        for opt, state in zip(actor_opts, checkpoint["actor_opt"], strict=True):
            opt.load_state_dict(state)
        critic_opt.load_state_dict(checkpoint["critic_opt"])
    run.start("happo", args, command)

    def act(obs: torch.Tensor, mask: torch.Tensor):
        logits = actors.logits(obs, mask)
        actions, logp = sample(logits)
        return actions, logp, torch.softmax(logits, -1)

    def save() -> None:
        run.save(
            {
                "algo": "happo",
                "args": to_jsonable(args),
                "obs_size": D,
                "state_size": env.state_size,
                "agents": N,
                "actor": actors.state_dict(),
                "critic": critic.state_dict(),
                "value_norm": value_norm.state_dict(),
                "actor_opt": [o.state_dict() for o in actor_opts],
                "critic_opt": critic_opt.state_dict(),
                "env_steps": env_steps,
                "iteration": iteration,
                "wall_time_s": clock(),
            }
        )

    row: dict = {}
    with progress_bar(args.total_steps, env_steps, progress) as advance:
        while env_steps < args.total_steps:
            started = clock()
            frac = 1.0 - env_steps / args.total_steps if args.anneal_lr else 1.0
            for opt in actor_opts:
                opt.param_groups[0]["lr"] = frac * args.actor_lr
            critic_opt.param_groups[0]["lr"] = frac * args.critic_lr

            ro = collector.collect(T, act)
            collected = clock()
            adv, returns = advantages(critic, value_norm, ro, args.gamma, args.gae_lambda)
            norm_adv = ((adv - adv.mean()) / (adv.std() + 1e-8)).reshape(T * E)

            # the actors, one after another in a random order, each seeing the factor M of those before
            factor = torch.ones(T * E)
            stats = {"pg_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
            for i in torch.randperm(N).tolist():
                actor, opt = actors.actors[i], actor_opts[i]
                obs, mask = ro.obs[:, :, i].reshape(T * E, D), ro.mask[:, :, i].reshape(T * E, -1)
                actions, old_logp = ro.actions[:, :, i].reshape(T * E), ro.logp[:, :, i].reshape(T * E)
                weighted = factor * norm_adv
                for _ in range(args.epochs):
                    for mb in torch.randperm(T * E).chunk(args.minibatches):
                        logp, entropy = log_prob_entropy(actor.logits(obs[mb], mask[mb]), actions[mb])
                        ratio = (logp - old_logp[mb]).exp()
                        a = weighted[mb]
                        pg_loss = -torch.min(ratio * a, ratio.clamp(1 - args.clip, 1 + args.clip) * a).mean()
                        loss = pg_loss - args.entropy_coef * entropy.mean()
                        opt.zero_grad()
                        loss.backward()
                        nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
                        opt.step()
                with torch.no_grad():
                    logp, entropy = log_prob_entropy(actor.logits(obs, mask), actions)
                    log_ratio = logp - old_logp
                    factor = factor * log_ratio.exp()
                    stats["pg_loss"] += float(pg_loss.detach()) / N
                    stats["entropy"] += float(entropy.mean()) / N
                    stats["approx_kl"] += float((log_ratio.exp() - 1 - log_ratio).mean()) / N
                    stats["clipfrac"] += float(((log_ratio.exp() - 1).abs() > args.clip).float().mean()) / N

            value_loss = update_critic(
                critic,
                critic_opt,
                value_norm,
                ro.state.reshape(T * E, -1),
                returns.reshape(-1),
                args.epochs,
                args.minibatches,
                args.max_grad_norm,
            )
            for i, actor in enumerate(actors.actors):
                actor.norm.update(ro.obs[:, :, i])
            critic.norm.update(ro.state)

            env_steps += T * E
            iteration += 1
            sps = T * E * N / max(clock() - started, 1e-9)
            row = iteration_row(
                iteration,
                env_steps,
                env_steps * N,
                clock(),
                sps,
                ro.stats,
                {
                    "collect_s": collected - started,
                    "update_s": clock() - collected,
                    **stats,
                    "value_loss": value_loss,
                    "factor_std": float(factor.std()),
                    "actor_lr": frac * args.actor_lr,
                },
            )
            run.log(row)
            advance(T * E, row)
            if iteration % args.checkpoint_every == 0:
                save()
    save()
    summary = {
        "algo": "happo",
        "env_steps": env_steps,
        "agent_steps": env_steps * N,
        "iterations": iteration,
        "wall_time_s": clock(),
        "last": row,
    }
    run.finish(summary)
    return summary


#: The per-slot actors of a checkpoint as one module (see ``AgentActors.forward``).
policy = agent_actors_policy
