"""The PettingZoo parallel API over one environment of the vectorised simulation, so MARL libraries
and PettingZoo's own conformance tests can drive the core unchanged."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from gymnasium.spaces import Box, Discrete
from pettingzoo import ParallelEnv

from .env import EnvConfig, VectorEnv
from .params import NUM_ACTIONS


class PharosParallelEnv(ParallelEnv[str, np.ndarray, int]):
    """The N UAVs of one ``VectorEnv`` environment as agents ``uav_0 … uav_{N-1}``, all sharing
    the team reward of Eq. 4.

    >>> env = PharosParallelEnv(EnvConfig(num_uavs=5, max_steps=20))
    >>> obs, infos = env.reset(seed=0)
    >>> obs, rewards, terminations, truncations, infos = env.step({a: 0 for a in env.agents})

    The config's ``num_envs`` and ``autoreset`` are replaced by 1 and False. Episodes never
    terminate (arrivals get new destinations); they are truncated at ``max_steps``, after which
    ``agents`` is empty until the next ``reset``. Actions pass through the shield when the config
    has it on; ``infos[agent]["action"]`` is the action actually executed.
    """

    metadata = {"name": "pharos_v1", "render_modes": []}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (render_modes is empty)")
        self.render_mode = None
        self.env = VectorEnv(replace(config or EnvConfig(), num_envs=1, autoreset=False))
        self.possible_agents = [f"uav_{i}" for i in range(self.env.num_uavs)]
        self.agents: list[str] = []
        # one space object per agent, so seeding one agent's space leaves the others alone
        self.observation_spaces = {
            a: Box(-np.inf, np.inf, (self.env.obs_size,), np.float32) for a in self.possible_agents
        }
        self.action_spaces = {a: Discrete(NUM_ACTIONS) for a in self.possible_agents}
        self.state_space = Box(-np.inf, np.inf, (self.env.state_size,), np.float32)
        self._state: np.ndarray | None = None

    @property
    def max_steps(self) -> int:
        return self.env.config.max_steps

    def observation_space(self, agent: str) -> Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Discrete:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; the same seed gives the same world, missions and pedestrians."""
        obs, state, mask = self.env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self._state = state[0]
        masks = mask[0].astype(np.int8)
        return (
            dict(zip(self.agents, obs[0], strict=True)),
            {a: {"action_mask": m} for a, m in zip(self.agents, masks, strict=True)},
        )

    def step(
        self, actions: dict[str, int]
    ) -> tuple[
        dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        """Advance one step; ``actions`` needs an action index in 0..6 for every live agent."""
        if not self.agents:
            raise RuntimeError("the episode is over (or was never started); call reset()")
        missing = [a for a in self.agents if a not in actions]
        unknown = sorted(set(actions) - set(self.agents))
        if missing or unknown:
            raise ValueError(
                f"actions must name exactly the live agents; missing {missing}, unknown {unknown}"
            )
        result = self.env.step(np.array([[actions[a] for a in self.agents]]))
        agents = self.agents
        reward = float(result.reward.total[0])
        truncated = bool(result.truncated[0])
        conflicts = {
            "proposed": {k: int(v[0]) for k, v in result.proposed.as_dict().items()},
            "executed": {k: int(v[0]) for k, v in result.executed.as_dict().items()},
        }
        masks = result.action_mask[0].astype(np.int8)
        executed = result.actions[0].tolist()
        infos = {
            a: {"action_mask": m, "action": act, "conflicts": conflicts}
            for a, m, act in zip(agents, masks, executed, strict=True)
        }
        self._state = result.state[0]
        if truncated:
            self.agents = []
        return (
            dict(zip(agents, result.obs[0], strict=True)),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, False),
            dict.fromkeys(agents, truncated),
            infos,
        )

    def state(self) -> np.ndarray:
        """The centralised critic's input ``[p_min, p_max, o_1, …, o_N]`` (float32, 6 + N·D)."""
        if self._state is None:
            raise RuntimeError("call reset() before state()")
        return self._state
