"""Vectorised simulation: E environments × N UAVs stepped at once, batch-first, no per-agent loop."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .generate import city_world, paper_world
from .geometry import dot3, exclusive_space
from .humans import draw_velocities, step_humans
from .leases import move_box, reserved_moves
from .observation import Observation, get_spec, global_state, observe
from .params import ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS, Params
from .reward import TeamReward, collision_penalty, progression, team_reward
from .scenario import Scenario
from .shield import Conflicts, human_distance2, lease_cells, shared_cells, shield
from .world import World, WorldBatch


@dataclass
class EnvConfig:
    """What a VectorEnv simulates."""

    num_envs: int = 16
    """E: environments stepped together."""
    num_uavs: int = 10
    """N: UAVs per environment."""
    num_humans: int = 10
    """H: pedestrians per environment (ignored when humans is off)."""
    num_buildings: int = 10
    """Buildings per generated paper-setting world."""
    layout: Literal["paper", "city"] = "paper"
    """Procedural generator: the paper's 30×30×10 m box, or a street-grid city."""
    size: tuple[int, int, int] = (30, 30, 10)
    """World size in metres (cells of 1 m)."""
    layouts: int = 32
    """How many generated layouts an episode's envs draw from (refreshed by reset(seed))."""
    world: World | None = None
    """A fixed world (e.g. from a scenario or a map) instead of generated layouts."""
    humans: bool = True
    buildings: bool = True
    shield: bool = True
    """Pass actions through the shield; when off, only moves that leave the world become hover."""
    obs_spec: str = "pharos-v1"
    fleet_size: int | None = None
    """K of the observation (id = slot mod K, κ = K − 1); defaults to num_uavs."""
    max_steps: int = 200
    """Episodes are truncated after this many steps."""
    autoreset: bool = True
    params: Params = field(default_factory=lambda: DEFAULT_PARAMS)


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray
    """(E, N, D) observations after the step (of the new episode where one was truncated)."""
    state: np.ndarray
    """(E, S) global state."""
    action_mask: np.ndarray
    """(E, N, 7) static action masks."""
    reward: TeamReward
    """Team reward (E,) and its components."""
    proposed: Conflicts
    """Conflicts the preferred actions would have caused."""
    executed: Conflicts
    """Conflicts of the executed leases (zero with the shield on)."""
    actions: np.ndarray
    """(E, N) executed actions."""
    lease_min: np.ndarray
    lease_max: np.ndarray
    arrivals: np.ndarray
    """(E, N) UAVs that reached their destination this step (and got a new one)."""
    truncated: np.ndarray
    """(E,) the episode hit max_steps."""
    final_obs: np.ndarray | None = None
    """On truncation with autoreset: the last observation of the old episode (for bootstrapping)."""
    final_state: np.ndarray | None = None


class VectorEnv:
    """E × N UAVs in E independent worlds of identical size.

    >>> env = VectorEnv(EnvConfig(num_envs=4, num_uavs=10))
    >>> obs, state, mask = env.reset(seed=0)
    >>> result = env.step(np.zeros((4, 10), dtype=int))
    """

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        c = self.config
        self.spec = get_spec(c.obs_spec)
        self.params = c.params
        self.fleet_size = c.fleet_size or c.num_uavs
        self.num_envs, self.num_uavs = c.num_envs, c.num_uavs
        self.num_humans = c.num_humans if c.humans else 0
        self.obs_size = self.spec.size
        self.state_size = 6 + self.num_uavs * self.obs_size
        self._pool: list[World] = []
        self._start: dict | None = None  # a scenario's initial state, when reset from one
        self.rng = np.random.default_rng()
        self.t = 0

    # --- layouts ----------------------------------------------------------------------------
    def _make_world(self, seed: int) -> World:
        c = self.config
        if c.layout == "city":
            w = city_world(seed, c.size, params=self.params)
        else:
            w = paper_world(seed, c.num_buildings, c.size, params=self.params)
        if not c.buildings:
            w = World(w.p_min, w.p_max, w.cell, None, params=self.params)
        return w

    def _refresh_pool(self) -> None:
        c = self.config
        if c.world is not None:
            w = (
                c.world
                if c.buildings
                else World(
                    c.world.p_min, c.world.p_max, c.world.cell, None, c.world.origin, params=self.params
                )
            )
            self._pool = [w]
        else:
            seeds = self.rng.integers(0, 2**63 - 1, size=max(1, min(c.layouts, c.num_envs)))
            self._pool = [self._make_world(int(s)) for s in seeds]

    # --- episodes ---------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, scenario: Scenario | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start new episodes in every env → obs (E, N, D), state (E, S), action masks (E, N, 7).

        With a scenario, every env starts from its world, UAVs and humans (later episodes too);
        the seed then only drives human motion and new destinations.
        """
        if scenario is not None:
            self._start = self._scenario_start(scenario)
            self.rng = np.random.default_rng(scenario.seed if seed is None else seed)
        elif seed is not None or not self._pool:
            self._start = None
            self.rng = np.random.default_rng(seed)
            self._refresh_pool()
        self._start_episodes()
        return self._obs.obs, global_state(self.world, self._obs.obs), self._obs.action_mask

    def _scenario_start(self, scenario: Scenario) -> dict:
        if len(scenario.uavs) != self.num_uavs:
            raise ValueError(
                f"the scenario has {len(scenario.uavs)} UAVs but the env was built for {self.num_uavs}"
            )
        world = scenario.to_world(self.params)
        if not self.config.buildings:
            world = World(world.p_min, world.p_max, world.cell, None, world.origin, params=self.params)
        self._pool = [world]
        self.num_humans = len(scenario.humans) if self.config.humans else 0
        humans = scenario.humans[: self.num_humans]
        return {
            "cells": world.cell_index(np.array([u.position for u in scenario.uavs])),
            "dest": world.cell_index(np.array([u.destination for u in scenario.uavs])),
            "velocity": np.array([u.velocity or (0.0, 0.0, 0.0) for u in scenario.uavs], dtype=float),
            "human_pos": np.array([h.position for h in humans], dtype=float).reshape(-1, 2),
            "human_vel": np.array([h.velocity for h in humans], dtype=float).reshape(-1, 2),
        }

    def _start_episodes(self) -> None:
        E, N, H = self.num_envs, self.num_uavs, self.num_humans
        picks = self.rng.integers(0, len(self._pool), size=E)
        self.world = WorldBatch([self._pool[i] for i in picks])
        self.mission_age = np.zeros((E, N), dtype=np.int64)
        self.t = 0
        if self._start is not None:
            start = self._start
            self.cells = np.broadcast_to(start["cells"], (E, N, 3)).copy()
            self.dest_cells = np.broadcast_to(start["dest"], (E, N, 3)).copy()
            self.velocity = np.broadcast_to(start["velocity"], (E, N, 3)).copy()
            self.human_pos = np.broadcast_to(start["human_pos"], (E, H, 2)).copy()
            self.human_vel = np.broadcast_to(start["human_vel"], (E, H, 2)).copy()
            self._obs = self._observe()
            return
        starts = np.stack(
            [self.world.worlds[e].sample_cells(self.rng, N, destinations=False) for e in range(E)]
        )
        self.cells = starts
        self.velocity = np.zeros((E, N, 3))
        self.dest_cells = self._new_destinations(
            np.ones((E, N), dtype=bool), starts, np.zeros((E, N, 3), int)
        )
        lo, hi = self.world.p_min[:2], self.world.p_max[:2]
        self.human_pos = self.rng.uniform(lo, hi, size=(E, H, 2))
        self.human_vel = draw_velocities(self.rng, (E, H))
        self._obs = self._observe()

    def _new_destinations(self, which: np.ndarray, cells: np.ndarray, dest: np.ndarray) -> np.ndarray:
        """Fresh destinations for the UAVs flagged in which (E, N), never the UAV's own cell."""
        dest = dest.copy()
        todo = which.copy()
        for _ in range(16):  # a redraw is needed only when a draw hits the UAV's own cell
            env = np.nonzero(todo)[0]
            dest[todo] = self.world.sample_destinations(self.rng, env)
            todo &= np.all(dest == cells, axis=-1)
            if not todo.any():
                break
        return dest

    @property
    def positions(self) -> np.ndarray:
        """(E, N, 3) UAV centres (cell centres)."""
        return self._positions

    @property
    def destinations(self) -> np.ndarray:
        """(E, N, 3) destination cell centres."""
        return self._destinations

    # cell indices are the state; their centres are kept alongside, refreshed on every assignment
    @property
    def cells(self) -> np.ndarray:
        """(E, N, 3) cell index of each UAV."""
        return self._cells

    @cells.setter
    def cells(self, value: np.ndarray) -> None:
        """(Placing UAVs: each one's lease is its cell; ``step`` sets the lease it flew.)"""
        self._cells = value
        self._positions = self.world.cell_centre(value)
        self._lease_lo, self._lease_hi = value, value + 1

    @property
    def dest_cells(self) -> np.ndarray:
        """(E, N, 3) cell index of each UAV's destination."""
        return self._dest_cells

    @dest_cells.setter
    def dest_cells(self, value: np.ndarray) -> None:
        self._dest_cells = value
        self._destinations = self.world.cell_centre(value)

    def _reserved(self) -> np.ndarray:
        """The service's reserved-cell mask (``airspace.leases``): each UAV's last lease — from
        the cell it came from to the one it is in, valid until the end of the next step — is
        reserved for it, so moves into another's are off the table for policy and shield alike."""
        world, (E, N) = self.world, self.cells.shape[:2]
        taken = reserved_moves(
            E * world.npad,
            world.keys(self._lease_lo).ravel(),
            world.keys(self._lease_hi - 1).ravel(),
            world.keys(self.cells).ravel(),
            world.action_offsets,
        )
        return taken.reshape(E, N, -1)

    def _observe(self, positions: np.ndarray | None = None) -> Observation:
        return observe(
            self.spec.name,
            self.world,
            self.positions if positions is None else positions,
            self.velocity,
            self.destinations,
            self.human_pos,
            self.human_vel,
            self.fleet_size,
            self.params,
            reserved=self._reserved(),
        )

    def preferences_from_actions(self, actions: np.ndarray) -> np.ndarray:
        """Discrete actions → preference scores: the chosen action, then hover, then the other
        moves by progress towards the destination (which only matters when the shield pushes)."""
        to_goal = self.destinations - self.positions  # (E, N, 3)
        steps = ACTIONS * self.world.cell
        d2_now = dot3(to_goal, to_goal)[..., None]
        d2_next = d2_now - 2 * to_goal @ steps.T + dot3(steps, steps)
        prefs = np.clip(np.sqrt(d2_now) - np.sqrt(np.maximum(d2_next, 0.0)), -1.0, 1.0)
        prefs[..., HOVER] = 2.0
        np.put_along_axis(prefs, actions[..., None], 3.0, axis=-1)
        return prefs

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every env one step. actions: (E, N) action indices, or (E, N, 7) preferences."""
        actions = np.asarray(actions)
        E, N = self.num_envs, self.num_uavs
        if actions.shape == (E, N):
            if (
                not np.issubdtype(actions.dtype, np.integer)
                or actions.min() < 0
                or actions.max() >= NUM_ACTIONS
            ):
                raise ValueError("actions must be integers in 0..6")
            prefs = self.preferences_from_actions(actions)
        elif actions.shape == (E, N, NUM_ACTIONS):
            prefs = actions.astype(np.float64)
            if not np.all(np.isfinite(prefs)):
                raise ValueError("preferences must be finite")
        else:
            raise ValueError(
                f"actions must have shape {(E, N)} or {(E, N, NUM_ACTIONS)}, got {actions.shape}"
            )
        if self.t >= self.config.max_steps:
            raise RuntimeError("the episode is over (max_steps reached): call reset()")
        world, cell, params = self.world, self.world.cell, self.params
        keys = self._obs.keys
        proposed_actions = np.argmax(prefs, axis=-1)  # first maximum: the shield's own tie rule
        human_d2 = human_distance2(
            world,
            self.cells,
            self.human_pos,
            self.human_vel,
            max(params.human_clearance, params.mu / 2),
            params,
            self._obs.humans.pairs,
        )
        near_human = (
            np.take_along_axis(human_d2, proposed_actions[..., None], -1)[..., 0] <= (params.mu / 2) ** 2
        )
        shared, building, outside = self._lease_stats(keys, proposed_actions)
        proposed = Conflicts((shared > 0).sum(-1), building.sum(-1), outside.sum(-1), near_human.sum(-1))
        if self.config.shield:
            executed_actions = shield(
                world,
                self.cells,
                prefs,
                self.mission_age,
                self.human_pos,
                self.human_vel,
                params,
                human_d2,
                observation=self._obs,
            ).actions
        else:  # the world box is physical; everything else is only penalised
            executed_actions = np.where(outside, HOVER, proposed_actions)
        shared, building, outside = self._lease_stats(keys, executed_actions)

        previous = self.positions
        lease_min, lease_max = exclusive_space(previous, executed_actions, cell)
        move = ACTIONS[executed_actions]
        before = self.cells
        self.cells = before + move
        self._lease_lo, self._lease_hi = move_box(before, self.cells)  # flown; held one more step
        self.velocity = move * (cell / params.dt)
        self.human_pos, self.human_vel = step_humans(
            self.rng, self.human_pos, self.human_vel, world.p_min[:2], world.p_max[:2], params.dt
        )
        current = previous + move * cell
        r_l, r_g = progression(previous, current, self.destinations, params)
        arrived = r_l > 0
        if arrived.any():
            self.dest_cells = self._new_destinations(arrived, self.cells, self.dest_cells)
        self.mission_age = np.where(arrived, 0, self.mission_age + 1)
        self._obs = obs = self._observe(current)

        human_hits = obs.humans.collisions
        p_s = collision_penalty(shared, world.centre_collisions[world.static(obs.keys)], human_hits, cell)
        p_f = obs.humans.fear_features[..., 0]  # fear of the motion just made, at the new state
        reward = team_reward(p_s, p_f, r_l, r_g, params)
        executed = Conflicts(
            (shared > 0).sum(-1), building.sum(-1), outside.sum(-1), (human_hits > 0).sum(-1)
        )
        self.t += 1
        truncated = np.full(E, self.t >= self.config.max_steps)
        final_obs = final_state = None
        if truncated.any() and self.config.autoreset:
            final_obs, final_state = obs.obs, global_state(world, obs.obs)
            self._start_episodes()
            obs = self._obs
        return StepResult(
            obs=obs.obs,
            state=global_state(self.world, obs.obs),
            action_mask=obs.action_mask,
            reward=reward,
            proposed=proposed,
            executed=executed,
            actions=executed_actions,
            lease_min=lease_min,
            lease_max=lease_max,
            arrivals=arrived,
            truncated=truncated,
            final_obs=final_obs,
            final_state=final_state,
        )

    def _lease_stats(self, keys: np.ndarray, actions: np.ndarray):
        """For leases from the current cells: shared cells (E, N), meets a building (E, N),
        leaves the world (E, N)."""
        world = self.world
        cells = lease_cells(world, keys, actions)
        moving = actions != HOVER
        shared = shared_cells(world, cells, moving)
        static = world.static(cells)
        outside, blocked = world.outside[static], world.blocked[static]
        there_outside = outside[..., 1]
        building = (blocked[..., 0] & ~outside[..., 0]) | (moving & blocked[..., 1] & ~there_outside)
        return shared, building, moving & there_outside
