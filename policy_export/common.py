"""What MAPPO, HAPPO and HATRPO share: the training setting, the networks with their input
normalisation, value normalisation, rollout collection through the shield, the centralised critic
(GAE and its update), and the run directory (metrics, checkpoints, progress bar).

Shield decision: training runs with the shield on, exactly as evaluation and the service do, so the
policy learns the dynamics it will be deployed in (and rollouts never contain executed collisions).
Because the shield silently repairs unsafe choices, each UAV whose sampled action it overrode costs
the team ``intervention_penalty``; the policy thus learns to propose safe actions itself.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from airspace import NUM_ACTIONS, EnvConfig, VectorEnv
from airspace.params import DEFAULT_PARAMS

# ---------------------------------------------------------------------------------------------
# the setting trained on


@dataclass
class EnvArgs:
    """The simulated setting (shared by all algorithms)."""

    uavs: int = 10
    """N: UAVs per environment; also K, the fleet size of the observation's id feature."""
    humans: int = 10
    """H: pedestrians per environment (0: none)."""
    buildings: bool = True
    """Generate buildings (the paper's setting) or an empty 30×30×10 m box."""
    num_buildings: int = 10
    """Buildings per generated world."""
    envs: int = 256
    """E: environments stepped together, in-process."""
    spec: str = "pharos-v1"
    """Observation spec the policy is trained on (recorded in the model card)."""
    layouts: int = 32
    """Distinct generated worlds the envs draw from; redrawn every ``refresh_episodes`` episodes."""
    refresh_episodes: int = 2
    """Episodes between fresh draws of the worlds (a draw costs about 8 ms per world)."""
    max_steps: int = 200
    """Episode length (truncation, bootstrapped)."""
    shield: bool = True
    """Train with the shield on (see the module docstring)."""
    intervention_penalty: float = 1.0
    """Subtracted from the team reward per UAV whose sampled action the shield overrode."""
    beta_f: float = DEFAULT_PARAMS.beta_f
    """β^f, the fear weight of the team reward (Eq. 4); Table 1's 2.5 unless set."""


def env_config(a: EnvArgs, num_envs: int | None = None) -> EnvConfig:
    return EnvConfig(
        num_envs=num_envs or a.envs,
        num_uavs=a.uavs,
        num_humans=a.humans,
        humans=a.humans > 0,
        buildings=a.buildings,
        num_buildings=a.num_buildings,
        layouts=a.layouts,
        shield=a.shield,
        obs_spec=a.spec,
        max_steps=a.max_steps,
        params=replace(DEFAULT_PARAMS, beta_f=a.beta_f),
    )


# ---------------------------------------------------------------------------------------------
# networks


def layer(n_in: int, n_out: int, gain: float = math.sqrt(2)) -> nn.Linear:
    """A linear layer with orthogonal weights and zero bias (the PPO implementation detail)."""
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, gain)
    nn.init.zeros_(lin.bias)
    return lin


def mlp(n_in: int, hidden: int, layers: int, n_out: int, out_gain: float) -> nn.Sequential:
    dims = [n_in] + [hidden] * layers
    parts: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        parts += [layer(a, b), nn.ReLU()]
    return nn.Sequential(*parts, layer(dims[-1], n_out, out_gain))


class Normalizer(nn.Module):
    """Running mean and variance of (B, D) inputs; ``forward`` standardises and clips to ±clip.

    The statistics are buffers, so they travel in checkpoints and are frozen into the ONNX export.
    """

    def __init__(self, size: int, clip: float = 10.0):
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-self.clip, self.clip)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * torch.sqrt(self.var + 1e-8) + self.mean

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge a batch's moments into the running ones (Chan et al.'s parallel formula)."""
        x = x.reshape(-1, self.mean.shape[0]).double()
        n = x.shape[0]
        mean, var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean.double()
        new_mean = self.mean.double() + delta * n / total
        m2 = self.var.double() * self.count + var * n + delta**2 * self.count * n / total
        self.mean.copy_(new_mean.float())
        self.var.copy_((m2 / total).float())
        self.count.copy_(total)


class Actor(nn.Module):
    """π(a | o): observation (B, D) and static action mask (B, 7) → masked logits (B, 7).

    ``forward`` returns action probabilities; it is what the ONNX export runs.
    """

    def __init__(self, obs_size: int, hidden: int, layers: int):
        super().__init__()
        self.norm = Normalizer(obs_size)
        self.net = mlp(obs_size, hidden, layers, NUM_ACTIONS, out_gain=0.01)

    def logits(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return torch.where(mask, self.net(self.norm(obs)), torch.full((), -1e9))

    def forward(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(obs, mask), dim=-1)


class AgentActors(nn.Module):
    """One actor per UAV slot (HAPPO, HATRPO).

    ``logits`` takes (E, N, ·) batches, slot i to actor i. ``forward`` has the shared actor's
    interface for the export: each row (B, D) goes to the actor its id feature (obs[:, 0] =
    slot mod K, K = the number of actors) names.
    """

    def __init__(self, agents: int, obs_size: int, hidden: int, layers: int):
        super().__init__()
        self.actors = nn.ModuleList(Actor(obs_size, hidden, layers) for _ in range(agents))

    def logits(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return torch.stack([a.logits(obs[:, i], mask[:, i]) for i, a in enumerate(self.actors)], dim=1)

    def forward(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        probs = torch.stack([a(obs, mask) for a in self.actors], dim=1)  # (B, K, 7)
        slot = obs[:, 0].round().long().clamp(0, len(self.actors) - 1)
        return probs.gather(1, slot[:, None, None].expand(-1, 1, NUM_ACTIONS))[:, 0]


def agent_actors_policy(checkpoint: dict[str, Any], trained: bool = True) -> AgentActors:
    """The per-slot actors of a HAPPO/HATRPO checkpoint (or fresh ones of their shape)."""
    a = checkpoint["args"]
    actors = AgentActors(checkpoint["agents"], checkpoint["obs_size"], a["hidden"], a["layers"])
    if trained:
        actors.load_state_dict(checkpoint["actor"])
    return actors.eval()


class Critic(nn.Module):
    """Centralised V(s) on the global state (B, S) → (B,), in value-normalised units."""

    def __init__(self, state_size: int, hidden: int, layers: int):
        super().__init__()
        self.norm = Normalizer(state_size)
        self.net = mlp(state_size, hidden, layers, 1, out_gain=1.0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(state)).squeeze(-1)


def sample(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical draw by Gumbel-max from masked logits (..., 7) → actions, log-probabilities."""
    u = torch.rand_like(logits).clamp_(1e-12, 1.0)
    actions = torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)
    logp = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    return actions, logp


def log_prob_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log π(a) and the entropy of masked logits (masked actions have probability 0)."""
    logp_all = torch.log_softmax(logits, -1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    return logp_all.gather(-1, actions[..., None])[..., 0], entropy


# ---------------------------------------------------------------------------------------------
# rollouts


@dataclass
class Rollout:
    """T steps of E envs × N UAVs."""

    obs: torch.Tensor
    """(T, E, N, D) observations the actions were sampled from."""
    mask: torch.Tensor
    """(T, E, N, 7) static action masks."""
    state: torch.Tensor
    """(T, E, S) global states."""
    actions: torch.Tensor
    """(T, E, N) sampled actions (what the policy proposed)."""
    logp: torch.Tensor
    """(T, E, N) their log-probabilities under the behaviour policy."""
    rewards: torch.Tensor
    """(T, E) team reward minus the intervention penalty."""
    truncated: torch.Tensor
    """(T, E) the episode was truncated after this step."""
    last_state: torch.Tensor
    """(E, S) the state after the last step (bootstrap)."""
    final_states: dict[int, torch.Tensor]
    """step t → (E, S) the last state of the episode truncated after step t."""
    stats: dict[str, float]
    """Per env-step means of the team reward and its parts, arrivals, conflicts, interventions."""


#: act(obs (E, N, D), mask (E, N, 7)) → sampled actions (E, N), their log-probabilities, probabilities
ActFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


class Collector:
    """Steps a ``VectorEnv`` with the policy's sampled actions, through the shield."""

    def __init__(self, a: EnvArgs, seed: int):
        self.args = a
        self.env = VectorEnv(env_config(a))
        self.rng = np.random.default_rng(seed)
        self.episodes = 0
        self._reset()

    def _reset(self) -> None:
        self.obs, self.state, self.mask = self.env.reset(seed=int(self.rng.integers(2**31)))

    def collect(self, steps: int, act: ActFn) -> Rollout:
        env, a = self.env, self.args
        E, N, D = env.num_envs, env.num_uavs, env.obs_size
        buf = Rollout(
            obs=torch.empty((steps, E, N, D)),
            mask=torch.empty((steps, E, N, NUM_ACTIONS), dtype=torch.bool),
            state=torch.empty((steps, E, env.state_size)),
            actions=torch.empty((steps, E, N), dtype=torch.long),
            logp=torch.empty((steps, E, N)),
            rewards=torch.empty((steps, E)),
            truncated=torch.zeros((steps, E), dtype=torch.bool),
            last_state=torch.empty(0),
            final_states={},
            stats={},
        )
        totals = dict.fromkeys(
            [
                "reward",
                "collision",
                "fear",
                "arrival",
                "progress",
                "arrivals",
                "proposed",
                "executed",
                "interventions",
            ],
            0.0,
        )
        for t in range(steps):
            obs, mask = torch.from_numpy(self.obs), torch.from_numpy(self.mask)
            buf.obs[t], buf.mask[t], buf.state[t] = obs, mask, torch.from_numpy(self.state)
            with torch.no_grad():
                actions, logp, probs = act(obs, mask)
            buf.actions[t], buf.logp[t] = actions, logp
            # the shield ranks by preference: the sampled action first, then the policy's order
            prefs = probs.double().numpy()
            sampled = actions.numpy()
            np.put_along_axis(prefs, sampled[..., None], 2.0, axis=-1)
            r = env.step(prefs)
            interventions = (r.actions != sampled).sum(-1)
            buf.rewards[t] = torch.from_numpy(r.reward.total - a.intervention_penalty * interventions)
            for part, value in r.reward.as_dict().items():
                totals["reward" if part == "total" else part] += float(value.sum())
            totals["arrivals"] += float(r.arrivals.sum())
            totals["proposed"] += float(r.proposed.total().sum())
            totals["executed"] += float(r.executed.total().sum())
            totals["interventions"] += float(interventions.sum())
            self.obs, self.state, self.mask = r.obs, r.state, r.action_mask
            if r.truncated.any():
                buf.truncated[t] = torch.from_numpy(r.truncated)
                buf.final_states[t] = torch.from_numpy(r.final_state)
                self.episodes += 1
                if self.episodes % a.refresh_episodes == 0:
                    self._reset()  # fresh worlds; the autoreset episode had not started yet
        buf.last_state = torch.from_numpy(self.state)
        buf.stats = {k: v / (steps * E) for k, v in totals.items()}
        return buf


# ---------------------------------------------------------------------------------------------
# the centralised critic


def advantages(
    critic: Critic, value_norm: Normalizer, ro: Rollout, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(γ, λ) on the team reward → advantages and returns, (T, E) each.

    A truncated episode is bootstrapped from V of its final state, and no advantage flows across
    the episode boundary.
    """
    T, E = ro.rewards.shape
    with torch.no_grad():
        values = value_norm.denormalize(critic(ro.state.reshape(T * E, -1))).reshape(T, E)
        next_values = torch.cat([values[1:], value_norm.denormalize(critic(ro.last_state))[None]])
        for t, final in ro.final_states.items():
            next_values[t] = value_norm.denormalize(critic(final))
    adv = torch.zeros_like(values)
    carry = torch.zeros(E)
    cont = (~ro.truncated).float()
    for t in reversed(range(T)):
        delta = ro.rewards[t] + gamma * next_values[t] - values[t]
        carry = delta + gamma * lam * cont[t] * carry
        adv[t] = carry
    return adv, adv + values


def update_critic(
    critic: Critic,
    optimizer: torch.optim.Optimizer,
    value_norm: Normalizer,
    states: torch.Tensor,
    returns: torch.Tensor,
    epochs: int,
    minibatches: int,
    max_grad_norm: float,
) -> float:
    """Regress V on value-normalised returns (states (B, S), returns (B,)); returns the last loss."""
    value_norm.update(returns[:, None])
    targets = ((returns - value_norm.mean) / torch.sqrt(value_norm.var + 1e-8)).detach()
    loss = torch.zeros(())
    for _ in range(epochs):
        for mb in torch.randperm(len(states)).chunk(minibatches):
            loss = 0.5 * ((critic(states[mb]) - targets[mb]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(critic.parameters(), max_grad_norm)
            optimizer.step()
    return float(loss.detach())


# ---------------------------------------------------------------------------------------------
# the run directory


def to_jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    return obj


class RunDir:
    """``RUNDIR/``: ``args.json`` (the algorithm, its arguments and the command), ``metrics.jsonl``
    (one line per iteration), ``checkpoint.pt`` (latest, written atomically) and ``summary.json``
    (when training finished)."""

    def __init__(self, path: str | os.PathLike[str], resume: bool):
        self.path = Path(path)
        self.checkpoint = self.path / "checkpoint.pt"
        self.metrics = self.path / "metrics.jsonl"
        if resume and not self.checkpoint.exists():
            raise FileNotFoundError(f"--resume: no checkpoint in {self.path}")
        if not resume and self.checkpoint.exists():
            raise FileExistsError(f"{self.path} already holds a run; pass --resume or choose another --out")
        self.path.mkdir(parents=True, exist_ok=True)

    def start(self, algo: str, args: Any, command: str) -> None:
        """Record the settings and append the command (a resumed run lists every command)."""
        path = self.path / "args.json"
        commands = json.loads(path.read_text())["commands"] if path.exists() else []
        record = {"algo": algo, "args": to_jsonable(args), "commands": [*commands, command]}
        path.write_text(json.dumps(record, indent=2) + "\n")

    def log(self, row: dict[str, float]) -> None:
        with self.metrics.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def save(self, payload: dict[str, Any]) -> None:
        tmp = self.checkpoint.with_suffix(".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, self.checkpoint)

    def load(self) -> dict[str, Any]:
        return torch.load(self.checkpoint, weights_only=False)

    def finish(self, summary: dict[str, Any]) -> None:
        (self.path / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


@contextmanager
def progress_bar(total: int, done: int, show: bool = True) -> Iterator[Callable[[int, dict], None]]:
    """A rich progress bar over env steps; yields ``advance(env_steps, row)``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[sps]:>7,.0f} agent-steps/s reward {task.fields[reward]:.2f}"),
        TextColumn("collisions {task.fields[proposed]:.3f} shield {task.fields[interventions]:.3f}"),
    )
    with Progress(*columns, disable=not show, refresh_per_second=2) as bar:
        task = bar.add_task(
            "train", total=total, completed=done, sps=0.0, reward=0.0, proposed=0.0, interventions=0.0
        )

        def advance(steps: int, row: dict) -> None:
            bar.update(
                task,
                advance=steps,
                sps=row["agent_steps_per_s"],
                reward=row["reward"],
                proposed=row["proposed"],
                interventions=row["interventions"],
            )

        yield advance


class Clock:
    """Wall time of a run across resumes."""

    def __init__(self, before: float = 0.0):
        self.before, self.start = before, time.perf_counter()

    def __call__(self) -> float:
        return self.before + time.perf_counter() - self.start


def iteration_row(
    iteration: int, env_steps: int, agent_steps: int, wall: float, sps: float, stats: dict, losses: dict
) -> dict[str, float]:
    return {
        "iteration": iteration,
        "env_steps": env_steps,
        "agent_steps": agent_steps,
        "wall_time_s": round(wall, 3),
        "agent_steps_per_s": sps,
        **stats,
        **losses,
    }
