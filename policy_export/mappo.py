"""MAPPO (Yu et al. 2022) for the Pharos airspace: one actor shared by all UAVs (the observation's
id feature tells them apart), a centralised critic on the global state, GAE, value normalisation,
the clipped surrogate and an entropy bonus, with the static action mask applied to the logits.

Rollouts come from the batched ``VectorEnv`` in this process, through the shield (see
``common`` for why, and for the intervention penalty). Reads top to bottom: Args, then ``train``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from .common import (
    Actor,
    Clock,
    Collector,
    Critic,
    EnvArgs,
    Normalizer,
    RunDir,
    advantages,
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
    """T: steps per env per iteration; a batch holds T × E × N agent samples."""
    gamma: float = 0.95
    """Discount γ (Table 1)."""
    gae_lambda: float = 0.95
    """GAE λ."""
    actor_lr: float = 0.005
    """Actor learning rate (Table 1)."""
    critic_lr: float = 0.002
    """Critic learning rate (Table 1)."""
    anneal_lr: bool = True
    """Decay both learning rates linearly to 0 over total_steps."""
    epochs: int = 5
    """Passes over each batch."""
    minibatches: int = 4
    """Minibatches per pass."""
    clip: float = 0.2
    """Surrogate clip ς (Table 1)."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    hidden: int = 64
    """Width of the hidden layers (actor and critic)."""
    layers: int = 2
    """Hidden layers (actor and critic)."""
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

    actor = Actor(D, args.hidden, args.layers)
    critic = Critic(env.state_size, args.hidden, args.layers)
    value_norm = Normalizer(1)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, eps=1e-5)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, eps=1e-5)
    if checkpoint is not None:
        actor.load_state_dict(checkpoint["actor"])
        critic.load_state_dict(checkpoint["critic"])
        value_norm.load_state_dict(checkpoint["value_norm"])
        actor_opt.load_state_dict(checkpoint["actor_opt"])
        critic_opt.load_state_dict(checkpoint["critic_opt"])
    run.start("mappo", args, command)

    def act(obs: torch.Tensor, mask: torch.Tensor):
        logits = actor.logits(obs.reshape(E * N, D), mask.reshape(E * N, -1))
        actions, logp = sample(logits)
        return actions.reshape(E, N), logp.reshape(E, N), torch.softmax(logits, -1).reshape(E, N, -1)

    def save() -> None:
        run.save(
            {
                "algo": "mappo",
                "args": to_jsonable(args),
                "obs_size": D,
                "state_size": env.state_size,
                "actor": actor.state_dict(),
                "critic": critic.state_dict(),
                "value_norm": value_norm.state_dict(),
                "actor_opt": actor_opt.state_dict(),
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
            if args.anneal_lr:
                frac = 1.0 - env_steps / args.total_steps
                actor_opt.param_groups[0]["lr"] = frac * args.actor_lr
                critic_opt.param_groups[0]["lr"] = frac * args.critic_lr

            ro = collector.collect(T, act)
            collected = clock()
            adv, returns = advantages(critic, value_norm, ro, args.gamma, args.gae_lambda)

            # the actor: every UAV's sample shares its env's (team) advantage
            B = T * E * N
            obs, mask = ro.obs.reshape(B, D), ro.mask.reshape(B, -1)
            actions, old_logp = ro.actions.reshape(B), ro.logp.reshape(B)
            norm_adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            norm_adv = norm_adv[:, :, None].expand(T, E, N).reshape(B)
            for _ in range(args.epochs):
                for mb in torch.randperm(B).chunk(args.minibatches):
                    logp, entropy = log_prob_entropy(actor.logits(obs[mb], mask[mb]), actions[mb])
                    log_ratio = logp - old_logp[mb]
                    ratio = log_ratio.exp()
                    a = norm_adv[mb]
                    pg_loss = -torch.min(ratio * a, ratio.clamp(1 - args.clip, 1 + args.clip) * a).mean()
                    loss = pg_loss - args.entropy_coef * entropy.mean()
                    actor_opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
                    actor_opt.step()
            with torch.no_grad():
                approx_kl = float(((ratio - 1) - log_ratio).mean())
                clipfrac = float(((ratio - 1).abs() > args.clip).float().mean())

            # the critic, then the input statistics for the next iteration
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
            actor.norm.update(obs)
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
                    "pg_loss": float(pg_loss.detach()),
                    "value_loss": value_loss,
                    "entropy": float(entropy.detach().mean()),
                    "approx_kl": approx_kl,
                    "clipfrac": clipfrac,
                    "actor_lr": actor_opt.param_groups[0]["lr"],
                },
            )
            run.log(row)
            advance(T * E, row)
            if iteration % args.checkpoint_every == 0:
                save()
    save()
    summary = {
        "algo": "mappo",
        "env_steps": env_steps,
        "agent_steps": env_steps * N,
        "iterations": iteration,
        "wall_time_s": clock(),
        "last": row,
    }
    run.finish(summary)
    return summary


def policy(checkpoint: dict, trained: bool = True) -> nn.Module:
    """The actor of a checkpoint (or a freshly initialised one of its shape):
    forward(obs (B, D), mask (B, 7)) → probabilities (B, 7)."""
    a = checkpoint["args"]
    actor = Actor(checkpoint["obs_size"], a["hidden"], a["layers"])
    if trained:
        actor.load_state_dict(checkpoint["actor"])
    return actor.eval()
