"""The controllers an evaluation compares. Each maps the env's state to (E, N, 7) preferences;
the env turns them into leases with the same bookkeeping for all, shielded only for Pharos.

Pharos and the greedy and hover references are the core's ``airspace.controllers`` (as in the
model card's evaluation); A-star (prioritised planning) and Ipopt (one NLP per step) are the
paper's baselines.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import numpy as np

from airspace import HOVER, VectorEnv
from airspace.controllers import Controller, greedy, hover_all, policy_controller
from airspace.fear import human_context
from airspace.params import DEFAULT_PARAMS
from airspace.route import RouteSettings

from .pibt import PibtOptions, pibt_controller

DEFAULT_MODEL = "models/pharos-mappo.onnx"


@dataclass
class ControllerSpec:
    """A named controller and how the env must be built for it."""

    name: str
    control: Controller
    shielded: bool
    """Pass its preferences through the shield (Pharos) or execute them as they are (baselines)."""
    obs_spec: str = "pharos-v1"
    fleet_size: int | None = None
    """K of the observation; None: the scenario's fleet size."""
    model: str | None = None


def astar_controller(node_budget: int = 2000) -> Controller:
    """Prioritised planning, replanned every step (the paper's A-star baseline).

    UAVs plan in slot order on the 6-connected grid with the Manhattan heuristic; a UAV planned
    earlier reserves both cells of its lease (here and its next cell), and those cells are blocked
    for the UAVs after it. Each search expands at most ``node_budget`` cells; when it runs out
    the UAV heads for the expanded cell nearest its destination. The first move of the path is
    the action.
    """

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        actions = np.zeros((env.num_envs, env.num_uavs), dtype=np.int64)
        for e in range(env.num_envs):
            world = env.world.worlds[e]
            reserved: set[int] = set()
            keys = world.key(env.cells[e])
            goals = world.key(env.dest_cells[e])
            for u in range(env.num_uavs):
                a = _first_move(world, int(keys[u]), int(goals[u]), reserved, node_budget)
                actions[e, u] = a
                reserved.add(int(keys[u]))
                reserved.add(int(keys[u] + world.action_offsets[a]))
        return env.preferences_from_actions(actions)

    return control


def _first_move(world, start: int, goal: int, reserved: set[int], budget: int) -> int:
    """A* over padded-grid keys from start to goal → the first action of the path (hover if none)."""
    if start == goal:
        return HOVER
    blocked, offsets = world.blocked, [int(o) for o in world.action_offsets[1:]]
    s0, s1, _ = (int(s) for s in world.strides)

    def h(k: int) -> int:
        dx = k // s0 - goal // s0
        dy = (k // s1) % world.padded_shape[1] - (goal // s1) % world.padded_shape[1]
        dz = k % s1 - goal % s1
        return abs(dx) + abs(dy) + abs(dz)

    first = {start: HOVER}
    g = {start: 0}
    frontier = [(h(start), 0, start)]
    best, best_h = start, h(start)
    expanded = 0
    while frontier and expanded < budget:
        _, cost, k = heapq.heappop(frontier)
        if cost > g[k]:
            continue
        if k == goal:
            return first[k]
        expanded += 1
        hk = h(k)
        if hk < best_h:
            best, best_h = k, hk
        for a, off in enumerate(offsets, start=1):
            n = k + off
            if blocked[n] or n in reserved or g.get(n, 1 << 30) <= cost + 1:
                continue
            g[n] = cost + 1
            first[n] = a if k == start else first[k]
            heapq.heappush(frontier, (cost + 1 + h(n), cost + 1, n))
    return first[best]


def _ipopt() -> Controller:
    from .ipopt import ipopt_controller  # casadi is an optional dependency

    return ipopt_controller()


def fear_weighted_policy(policy, weight: float) -> Controller:
    """The policy's probabilities times exp(−weight · F_i[k]) (the observation's fear feature of
    each move) as the shield's preferences: what a fear-averse deployment of the same model could
    do (``pharos:fear=W``; the service does not)."""

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        probs = policy(obs, mask).astype(np.float64)
        fear = human_context(
            env.positions, env.velocity, env.human_pos, env.human_vel, env.world.cell, env.params
        ).fear_features
        fear[..., HOVER] = 0.0
        return np.where(mask, probs * np.exp(-weight * fear), 0.0)

    return control


def route_controller(route: RouteSettings, policy=None) -> Controller:
    """Shield preferences from ``airspace.route.FearRoutes`` through ``route_preferences``, times
    the policy's probabilities raised to ``route.temper`` where a policy is given: what the service
    does with its ``route_*`` settings (``pharos``, ``pharos:route=W:sharp=S:temper=T:age=A``;
    ``route:route=W`` alone)."""
    from airspace.route import FearRoutes, route_preferences

    routes: list[FearRoutes] = []
    current: list[VectorEnv] = []

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        if not current or current[0] is not env or env.t == 0:  # a new episode: fields afresh
            current[:] = [env]
            routes[:] = [
                FearRoutes(w, route.fear, env.params, route.max_age, route.rebuild_limit)
                for w in env.world.worlds
            ]
        probs = None if policy is None else policy(obs, mask).astype(np.float64)
        prefs = np.zeros(mask.shape)
        for e, world in enumerate(env.world.worlds):
            if not routes[e].available:  # as in the service: the policy alone
                prefs[e] = probs[e] if probs is not None else np.where(mask[e], 1.0, 0.0)
                continue
            costs = routes[e].costs(
                world.key(env.cells[e]), world.key(env.dest_cells[e]), env.human_pos[e], env.human_vel[e]
            )
            prior = np.where(mask[e], 1.0, 0.0) if probs is None else probs[e]
            prefs[e] = route_preferences(costs, route.sharpness, prior, route.temper)
        return prefs

    return control


def _route_settings(options: dict[str, float]) -> RouteSettings:
    """``route=W:sharp=S:temper=T:age=A:rebuild=R`` on top of the service's defaults."""
    d = RouteSettings()
    return RouteSettings(
        options.get("route", d.fear),
        options.get("sharp", d.sharpness),
        options.get("temper", d.temper),
        int(options.get("age", d.max_age)),
        int(options.get("rebuild", d.rebuild_limit)),
    )


def _options(text: str) -> dict[str, float]:
    """ "key=value:key=value" → {key: value}."""
    options = {}
    for pair in filter(None, text.split(":")):
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"controller option {pair!r}: expected key=value")
        options[key] = float(value)
    return options


def make_controller(name: str, model: str | os.PathLike[str] | None = None) -> ControllerSpec:
    """``pharos`` (ONNX model + fear-aware routes + shield, as the service runs it), ``route``
    (the routes alone), ``astar``, ``ipopt``, ``greedy``, ``hover``, ``pibt``, ``pibt-fear`` or
    ``pibt-high``. ``pharos:route=W:sharp=S:temper=T:age=A:rebuild=R`` changes the service's
    ``RouteSettings`` (``pharos:route=0``: the policy alone); ``pharos:fear=W`` is
    ``fear_weighted_policy``; ``pibt…:key=value:…`` sets ``PibtOptions`` fields on top of the
    named one (``pibt:high=1:fear=1``)."""
    base, _, rest = name.partition(":")
    options = _options(rest)
    if base == "pharos":
        from airspace.policy import load_policy

        path = str(model or DEFAULT_MODEL)
        policy = load_policy(path)
        control = policy_controller(policy)
        known = {"fear", "route", "sharp", "temper", "age", "rebuild"}
        if options.keys() - known or ("fear" in options and len(options) > 1):
            raise ValueError(
                f"pharos options: fear=W or route=W:sharp=S:temper=T:age=A:rebuild=R (got {rest!r})"
            )
        route = _route_settings(options)
        if "fear" in options:  # the policy alone, reweighted by the fear of each move
            control = fear_weighted_policy(policy, options["fear"])
        elif route.fear > 0:  # what the service does (on worlds too large for routes: the policy alone)
            control = route_controller(route, policy)
        return ControllerSpec(name, control, True, policy.spec, policy.fleet_size, model=path)
    pibt_named = {
        "pibt": PibtOptions(),
        "pibt-fear": PibtOptions(fear=DEFAULT_PARAMS.beta_f / DEFAULT_PARAMS.alpha_g),
        "pibt-high": PibtOptions(high=True),
        "pibt-route": PibtOptions(fear_edges=RouteSettings.fear),
    }
    if base in pibt_named:
        known = {f.name for f in fields(PibtOptions)} - {"model"}
        unknown = options.keys() - known
        if unknown:
            raise ValueError(f"{base} options: {', '.join(sorted(known))} (got {', '.join(sorted(unknown))})")
        typed = {k: bool(v) if k == "high" else v for k, v in options.items()}
        opts = replace(pibt_named[base], **typed, model=str(model) if model else None)
        return ControllerSpec(name, pibt_controller(options=opts), False)
    if base == "route":
        if options.keys() - {"route", "sharp", "age", "rebuild"}:
            raise ValueError(f"route options: route=W:sharp=S:age=A:rebuild=R (got {rest!r})")
        return ControllerSpec(name, route_controller(_route_settings(options)), True)
    builders: dict[str, Callable[[], Controller]] = {
        "greedy": lambda: greedy,
        "hover": lambda: hover_all,
        "astar": astar_controller,
        "ipopt": _ipopt,
    }
    if base not in builders or options:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    return ControllerSpec(name, builders[base](), False)


CONTROLLERS: tuple[str, ...] = (
    "pharos",
    "pharos:route=0",
    "route",
    "astar",
    "ipopt",
    "greedy",
    "hover",
    "pibt",
    "pibt-fear",
    "pibt-high",
    "pibt-route",
)
