"""HATRPO (Kuba et al. 2022, heterogeneous-agent TRPO) for the Pharos airspace: a separate actor per
UAV slot, updated one agent at a time in a random order, each by a KL-constrained trust-region step
on the surrogate E[ratio · M · A] (M: the correction factor of the agents updated before it):
natural-gradient direction by conjugate gradient on Fisher-vector products, scaled to the KL
radius δ, then a backtracking line search that keeps KL ≤ δ and an improving surrogate. Same
centralised critic, GAE, value normalisation, masking and shielded rollouts as MAPPO (``common``).
Reads top to bottom: Args, the trust-region step, then ``train``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters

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
    kl_threshold: float = 0.01
    """δ: the trust region's radius in mean KL(π_old ‖ π_new)."""
    cg_iterations: int = 10
    """Conjugate-gradient iterations for the step direction."""
    cg_damping: float = 0.1
    """Added to the Fisher matrix's diagonal for stability."""
    line_search_steps: int = 10
    """Backtracking halvings tried before the step is rejected."""
    accept_ratio: float = 0.5
    """A step is accepted when the surrogate gains at least this share of the linear prediction."""
    critic_lr: float = 0.002
    """Critic learning rate (Table 1)."""
    critic_epochs: int = 5
    """Passes of the critic over each batch."""
    minibatches: int = 2
    """Critic minibatches per pass."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip of the critic."""
    hidden: int = 64
    """Width of the hidden layers (actors and critic)."""
    layers: int = 2
    """Hidden layers (actors and critic)."""
    threads: int = 1
    """torch intra-op threads; more only pays on an idle machine (the env runs on one core)."""
    checkpoint_every: int = 20
    """Iterations between checkpoints (one is always written at the end)."""


def conjugate_gradient(
    fvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int
) -> torch.Tensor:
    """Solve F x = b for symmetric positive-definite F given only x ↦ F x."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iterations):
        fp = fvp(p)
        alpha = rr / (p @ fp + 1e-12)
        x += alpha * p
        r -= alpha * fp
        rr_new = r @ r
        if rr_new < 1e-10:
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def trust_region_step(
    actor: nn.Module,
    obs: torch.Tensor,
    mask: torch.Tensor,
    actions: torch.Tensor,
    old_logp: torch.Tensor,
    weighted_adv: torch.Tensor,
    args: Args,
) -> dict[str, float]:
    """One TRPO update of ``actor`` on the surrogate mean(ratio · weighted_adv), KL ≤ δ."""
    params = [p for p in actor.parameters() if p.requires_grad]
    with torch.no_grad():
        old_log_probs = torch.log_softmax(actor.logits(obs, mask), -1)
        old_probs = old_log_probs.exp()

    def surrogate_and_kl() -> tuple[torch.Tensor, torch.Tensor]:
        log_probs = torch.log_softmax(actor.logits(obs, mask), -1)
        ratio = (log_probs.gather(-1, actions[:, None])[:, 0] - old_logp).exp()
        kl = (old_probs * (old_log_probs - log_probs)).sum(-1).mean()
        return (ratio * weighted_adv).mean(), kl

    surrogate, _ = surrogate_and_kl()
    g = parameters_to_vector(torch.autograd.grad(surrogate, params))

    def fvp(v: torch.Tensor) -> torch.Tensor:
        _, kl = surrogate_and_kl()
        grad_kl = parameters_to_vector(torch.autograd.grad(kl, params, create_graph=True))
        hv = parameters_to_vector(torch.autograd.grad(grad_kl @ v, params))
        return hv + args.cg_damping * v

    direction = conjugate_gradient(fvp, g, args.cg_iterations)
    shs = direction @ fvp(direction)
    full_step = torch.sqrt(2 * args.kl_threshold / (shs + 1e-12)) * direction
    expected = float(g @ full_step)
    old = parameters_to_vector(params).detach()
    accepted, kl_value, gain = 0.0, 0.0, 0.0
    with torch.no_grad():
        for k in range(args.line_search_steps):
            vector_to_parameters(old + 0.5**k * full_step, params)
            new_surrogate, kl = surrogate_and_kl()
            gain = float(new_surrogate - surrogate)
            if float(kl) <= args.kl_threshold and gain > 0 and gain >= args.accept_ratio * expected * 0.5**k:
                accepted, kl_value = 0.5**k, float(kl)
                break
        else:
            vector_to_parameters(old, params)
            gain = 0.0
    return {"step_fraction": accepted, "kl": kl_value, "surrogate_gain": gain}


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
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, eps=1e-5)
    if checkpoint is not None:
        actors.load_state_dict(checkpoint["actor"])
        critic.load_state_dict(checkpoint["critic"])
        value_norm.load_state_dict(checkpoint["value_norm"])
        critic_opt.load_state_dict(checkpoint["critic_opt"])
    run.start("hatrpo", args, command)

    def act(obs: torch.Tensor, mask: torch.Tensor):
        logits = actors.logits(obs, mask)
        actions, logp = sample(logits)
        return actions, logp, torch.softmax(logits, -1)

    def save() -> None:
        run.save(
            {
                "algo": "hatrpo",
                "args": to_jsonable(args),
                "obs_size": D,
                "state_size": env.state_size,
                "agents": N,
                "actor": actors.state_dict(),
                "critic": critic.state_dict(),
                "value_norm": value_norm.state_dict(),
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
            ro = collector.collect(T, act)
            collected = clock()
            adv, returns = advantages(critic, value_norm, ro, args.gamma, args.gae_lambda)
            norm_adv = ((adv - adv.mean()) / (adv.std() + 1e-8)).reshape(T * E)

            # the actors, one after another in a random order, each seeing the factor M of those before
            factor = torch.ones(T * E)
            stats = {"step_fraction": 0.0, "kl": 0.0, "surrogate_gain": 0.0}
            for i in torch.randperm(N).tolist():
                actor = actors.actors[i]
                obs, mask = ro.obs[:, :, i].reshape(T * E, D), ro.mask[:, :, i].reshape(T * E, -1)
                actions, old_logp = ro.actions[:, :, i].reshape(T * E), ro.logp[:, :, i].reshape(T * E)
                step = trust_region_step(actor, obs, mask, actions, old_logp, factor * norm_adv, args)
                for k, v in step.items():
                    stats[k] += v / N
                with torch.no_grad():
                    logp = torch.log_softmax(actor.logits(obs, mask), -1).gather(-1, actions[:, None])[:, 0]
                    factor = factor * (logp - old_logp).exp()

            value_loss = update_critic(
                critic,
                critic_opt,
                value_norm,
                ro.state.reshape(T * E, -1),
                returns.reshape(-1),
                args.critic_epochs,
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
                },
            )
            run.log(row)
            advance(T * E, row)
            if iteration % args.checkpoint_every == 0:
                save()
    save()
    summary = {
        "algo": "hatrpo",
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
