"""The paper's Ipopt baseline: each step, the team reward R of Eq. 4 as a smooth NLP over the UAVs'
continuous moves (at most one cell per axis), no look-ahead, solved by the Ipopt that casadi
bundles; the solution is rounded to the nearest statically feasible action (no move into a building or
out of the world; the lease bookkeeping does the rest, unshielded).

Smooth approximations: max(0, z) → softplus, min/max of two → ½(a + b) ∓ √(¼(a − b)² + ε²),
indicators 1[z ≤ 0] → a logistic, norms → √(|·|² + ε²). Humans are taken at their positions
predicted one step ahead (constant velocity), where the env evaluates fear and collisions.
"""

from __future__ import annotations

import numpy as np

from airspace import ACTIONS, VectorEnv
from airspace.params import Params

from .controllers import Controller

SHARP = 0.02
"""Width (m) of the smooth max/indicator approximations."""


def _softplus(z, w: float = SHARP):
    import casadi as ca

    return ca.fmax(z, 0) + w * ca.log1p(ca.exp(-ca.fabs(z) / w))  # no overflow for large |z|


def _smin(a, b, w: float = SHARP):
    import casadi as ca

    return 0.5 * (a + b) - ca.sqrt(0.25 * (a - b) ** 2 + w**2)


def _smax(a, b, w: float = SHARP):
    import casadi as ca

    return 0.5 * (a + b) + ca.sqrt(0.25 * (a - b) ** 2 + w**2)


def _below(z, w: float = SHARP):
    """≈ 1[z ≤ 0]."""
    import casadi as ca

    return 0.5 * (1.0 - ca.tanh(z / (2 * w)))


def build_problem(num_uavs: int, num_humans: int, buildings: np.ndarray, cell: float, params: Params):
    """An ``nlpsol`` whose parameters are [positions (N·3), destinations (N·3), human positions
    (H·2), human velocities (H·2)] and whose variables are the moves x (N·3) in cells; it
    minimises −R."""
    import casadi as ca

    N, H, p = num_uavs, num_humans, params
    x = ca.SX.sym("x", N, 3)
    par = ca.SX.sym("p", 6 * N + 4 * H)
    pos = ca.reshape(par[: 3 * N], 3, N).T
    dest = ca.reshape(par[3 * N : 6 * N], 3, N).T
    hpos = ca.reshape(par[6 * N : 6 * N + 2 * H], 2, H).T
    hvel = ca.reshape(par[6 * N + 2 * H :], 2, H).T
    nxt = pos + x * cell
    half = cell / 2

    def norm(v, eps=1e-3):
        return ca.sqrt(ca.sum2(v**2) + eps**2)

    # progression (Eq. 3)
    d_before = norm(dest - pos)
    d_after = norm(dest - nxt)
    reward = p.alpha_g * ca.sum1(d_before - d_after) + p.alpha_l * ca.sum1(_below(d_after - p.delta, 0.05))

    # collision (Eq. 1): Σ_u ½ Σ_{u'≠u} I = Σ over pairs of the smooth lease overlap volume
    lo = pos + _smin(0, x) * cell - half
    hi = pos + _smax(0, x) * cell + half
    if N > 1:
        i, j = np.triu_indices(N, 1)
        i, j = i.tolist(), j.tolist()
        overlap = _softplus(_smin(hi[i, :], hi[j, :]) - _smax(lo[i, :], lo[j, :]))
        volume = overlap[:, 0] * overlap[:, 1] * overlap[:, 2]
        reward -= p.beta_s * ca.sum1(volume)
    for b_lo, b_hi in np.asarray(buildings).reshape(-1, 2, 3):  # A_{u,b}: within μ/2 of a building
        gap = _softplus(ca.repmat(ca.DM(b_lo).T, N, 1) - nxt) + _softplus(
            nxt - ca.repmat(ca.DM(b_hi).T, N, 1)
        )
        reward -= p.beta_s * ca.sum1(_below(norm(gap) - p.mu / 2))
    v = x * (cell / p.dt)
    speed = norm(v, 0.1)
    for h in range(H):  # fear (Eq. 2) and A_{u,h}, against the human's predicted centre
        centre = ca.horzcat(hpos[h, 0] + hvel[h, 0] * p.dt, hpos[h, 1] + hvel[h, 1] * p.dt, p.human_height)
        r = ca.repmat(centre, N, 1) - nxt  # UAV → human, (N, 3)
        d = norm(r, p.distance_floor)
        reward -= p.beta_s * ca.sum1(_below(d - p.mu / 2))
        a = ca.horzcat(hvel[h, 0], hvel[h, 1], 0)
        cos_theta = ca.mtimes(v, a.T) / (speed * ca.sqrt(ca.sumsqr(a) + 1e-6))
        cos_phi = ca.sum2(v * r) / (speed * d)
        fear = (1 - cos_theta) * _softplus(cos_phi, 0.05) / d * _below(d - p.fear_radius, 0.1)
        reward -= p.beta_f * ca.sum1(fear)
    nlp = {"x": ca.reshape(x.T, -1, 1), "p": par, "f": -reward}
    options = {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.sb": "yes",
        "ipopt.max_iter": 60,
        "ipopt.tol": 1e-4,
    }
    return ca.nlpsol("step", "ipopt", nlp, options)


def round_moves(moves: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(…, 3) continuous moves in cells, (…, 7) statically feasible actions → (…) the nearest
    feasible action (hover is always feasible)."""
    distance2 = ((moves[..., None, :] - ACTIONS) ** 2).sum(-1)  # (…, 7)
    return np.argmin(np.where(mask, distance2, np.inf), axis=-1)


def ipopt_controller() -> Controller:
    """One NLP per env per step (built once per world and fleet size, its parameters refreshed)."""
    solvers: dict[tuple[int, int, int], object] = {}

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        actions = np.zeros((env.num_envs, env.num_uavs), dtype=np.int64)
        N, H = env.num_uavs, env.num_humans
        for e in range(env.num_envs):
            world = env.world.worlds[e]
            key = (id(world), N, H)
            if key not in solvers:
                solvers[key] = build_problem(N, H, world.buildings, world.cell, env.params)
            lo = (world.p_min + world.cell / 2 - env.positions[e]) / world.cell
            hi = (world.p_max - world.cell / 2 - env.positions[e]) / world.cell
            x0 = 0.5 * np.clip(env.destinations[e] - env.positions[e], -1, 1)
            par = np.concatenate(
                [
                    env.positions[e].ravel(),
                    env.destinations[e].ravel(),
                    env.human_pos[e].ravel(),
                    env.human_vel[e].ravel(),
                ]
            )
            sol = solvers[key](
                x0=x0.ravel(), p=par, lbx=np.maximum(lo, -1).ravel(), ubx=np.minimum(hi, 1).ravel()
            )
            actions[e] = round_moves(np.asarray(sol["x"]).reshape(N, 3), mask[e])
        return env.preferences_from_actions(actions)

    return control
