"""Slow, obviously-correct scalar versions of the model's equations, written straight from SPEC.md.

Pure Python on lists and tuples (one UAV, one human, one cell at a time), so that the vectorised
core in ``airspace/`` can be tested equal to them on random inputs (``test_equations.py``).
Nothing here is fast, batched or clever on purpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

#: Action index -> unit move; index order is the wire format (SPEC.md, Actions).
ACTIONS = ((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
MOVES = ACTIONS[1:]


@dataclass(frozen=True)
class RefParams:
    """SPEC.md's Table 1 values (kept separate from ``airspace.params`` on purpose)."""

    dt: float = 0.1
    delta: float = 0.02
    mu: float = 0.5
    human_height: float = 1.7
    fear_radius: float = 5.0
    epsilon: float = 0.3
    lookahead: int = 2
    beta_s: float = 100.0
    beta_f: float = 2.5
    alpha_l: float = 3.0
    alpha_g: float = 1.0
    distance_floor: float = 1e-6
    destination_clearance: float = 1.0


@dataclass(frozen=True)
class RefWorld:
    """World box, cell edge and buildings as ((x⁻, y⁻, z⁻), (x⁺, y⁺, z⁺)) tuples."""

    p_min: tuple
    p_max: tuple
    cell: float = 1.0
    buildings: tuple = field(default_factory=tuple)


# --- small vector helpers ------------------------------------------------------------------


def add(a, b):
    return tuple(a[k] + b[k] for k in range(3))


def sub(a, b):
    return tuple(a[k] - b[k] for k in range(3))


def scale(a, s):
    return tuple(a[k] * s for k in range(3))


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def norm(a):
    return math.sqrt(dot(a, a))


def sign(x):
    return (x > 0) - (x < 0)


# --- geometry (Eq. 1, Eq. 9) ---------------------------------------------------------------


def intersection_volume(a_min, a_max, b_min, b_max) -> float:
    """I(c_a, c_b): product over axes of max(0, min(maxes) − max(mins))."""
    volume = 1.0
    for k in range(3):
        volume *= max(0.0, min(a_max[k], b_max[k]) - max(a_min[k], b_min[k]))
    return volume


def point_cuboid_distance(p, c_min, c_max) -> float:
    """Distance from p to the nearest point of the cuboid (0 inside)."""
    nearest = tuple(min(max(p[k], c_min[k]), c_max[k]) for k in range(3))
    return norm(sub(p, nearest))


def exclusive_space(p, action: int, cell: float):
    """Eq. 9: c = [min(p, p') − e/2, max(p, p') + e/2] with p' = p + a·e."""
    nxt = add(p, scale(ACTIONS[action], cell))
    lo = tuple(min(p[k], nxt[k]) - cell / 2 for k in range(3))
    hi = tuple(max(p[k], nxt[k]) + cell / 2 for k in range(3))
    return lo, hi


# --- cells -----------------------------------------------------------------------------------


def world_shape(world: RefWorld):
    return tuple(round((world.p_max[k] - world.p_min[k]) / world.cell) for k in range(3))


def cell_of(world: RefWorld, p):
    """Index of the cell containing p."""
    return tuple(math.floor((p[k] - world.p_min[k]) / world.cell) for k in range(3))


def cell_centre(world: RefWorld, index):
    return tuple(world.p_min[k] + (index[k] + 0.5) * world.cell for k in range(3))


def cell_cube(world: RefWorld, index):
    lo = tuple(world.p_min[k] + index[k] * world.cell for k in range(3))
    hi = tuple(world.p_min[k] + (index[k] + 1) * world.cell for k in range(3))
    return lo, hi


def in_world(world: RefWorld, index) -> bool:
    shape = world_shape(world)
    return all(0 <= index[k] < shape[k] for k in range(3))


def cell_blocked(world: RefWorld, index) -> bool:
    """The cell's cube meets some building with positive volume."""
    lo, hi = cell_cube(world, index)
    return any(intersection_volume(lo, hi, b_lo, b_hi) > 0 for b_lo, b_hi in world.buildings)


def all_cells(world: RefWorld):
    sx, sy, sz = world_shape(world)
    return [(i, j, k) for i in range(sx) for j in range(sy) for k in range(sz)]


def destination_eligible(world: RefWorld, index, params: RefParams = RefParams()) -> bool:
    """Free cell whose centre is at distance ≥ clearance from every building (SPEC, Team reward)."""
    if not in_world(world, index) or cell_blocked(world, index):
        return False
    centre = cell_centre(world, index)
    return all(
        point_cuboid_distance(centre, lo, hi) >= params.destination_clearance for lo, hi in world.buildings
    )


# --- collision penalty (Eq. 1) -------------------------------------------------------------


def building_hits(p, buildings, params: RefParams = RefParams()) -> int:
    """Σ_b A_{u,b}: buildings within μ/2 of p (0 inside)."""
    return sum(1 for lo, hi in buildings if point_cuboid_distance(p, lo, hi) <= params.mu / 2)


def human_hits(p, humans, params: RefParams = RefParams()) -> int:
    """Σ_h A_{u,h}: humans whose centre (x, y, h̄) lies within μ/2 of p."""
    return sum(1 for h in humans if norm(sub((h[0], h[1], params.human_height), p)) <= params.mu / 2)


def shared_volume(leases, u: int) -> float:
    """Σ_{u'≠u} I(c_u, c_u') over leases [(min, max), ...]."""
    lo, hi = leases[u]
    return sum(intersection_volume(lo, hi, *leases[w]) for w in range(len(leases)) if w != u)


def collision_penalty(leases, u: int, n_building_hits: int, n_human_hits: int) -> float:
    """P^s_u = ½ Σ_{u'≠u} I(c_u, c_u') + Σ_{k∈H∪B} A_{u,k}."""
    return 0.5 * shared_volume(leases, u) + n_building_hits + n_human_hits


# --- human fear (Eq. 2) --------------------------------------------------------------------


def fear_term(p_u, v_u, p_h, a_h, params: RefParams = RefParams()) -> float:
    """One summand of Eq. 2; p_h is the human's 3-d centre, a_h its 3-d velocity (z = 0)."""
    to_human = sub(p_h, p_u)
    distance = norm(to_human)
    if distance > params.fear_radius:
        return 0.0
    speed = norm(v_u)
    if speed == 0:
        return 0.0  # a hovering UAV frightens nobody
    d = max(distance, params.distance_floor)
    walking = norm(a_h)
    cos_theta = dot(v_u, a_h) / (speed * walking) if walking > 0 else 0.0
    cos_phi = dot(v_u, to_human) / (speed * d)
    return (1.0 - cos_theta) * max(0.0, cos_phi) / d


def fear(p_u, v_u, humans, human_vels, params: RefParams = RefParams()) -> float:
    """P^f_u: Σ over humans (ground positions and velocities, 2-d) of Eq. 2's summand."""
    total = 0.0
    for h, a in zip(humans, human_vels, strict=True):
        total += fear_term(p_u, v_u, (h[0], h[1], params.human_height), (a[0], a[1], 0.0), params)
    return total


def fear_features(p, v, humans, human_vels, cell: float, params: RefParams = RefParams()):
    """F_i (SPEC item 7): fear of the current motion, then of each move p + e_k·e at e_k·e/Δt."""
    values = [fear(p, v, humans, human_vels, params)]
    for e in MOVES:
        step = scale(e, cell)
        values.append(fear(add(p, step), scale(step, 1.0 / params.dt), humans, human_vels, params))
    return values


# --- flight progression and team reward (Eq. 3, 4) -----------------------------------------


def progression(previous, current, destination, params: RefParams = RefParams()):
    """(R^l, R^g): arrival 1[d(p, p̃) < δ]; progress d(p_prev, p̃) − d(p, p̃)."""
    d_now = norm(sub(destination, current))
    d_before = norm(sub(destination, previous))
    return (1.0 if d_now < params.delta else 0.0), d_before - d_now


def team_reward(p_s, p_f, r_l, r_g, params: RefParams = RefParams()) -> float:
    """R = Σ_u (−β^s P^s − β^f P^f + α^l R^l + α^g R^g)."""
    total = 0.0
    for u in range(len(p_s)):
        total += (
            -params.beta_s * p_s[u]
            - params.beta_f * p_f[u]
            + params.alpha_l * r_l[u]
            + params.alpha_g * r_g[u]
        )
    return total


# --- observation (Eq. 5–8) -----------------------------------------------------------------


def repulsion(positions, i: int, kappa: int, params: RefParams = RefParams()):
    """ρ_i = Σ_{j ∈ kNN_κ(i)} (p_i − p_j)/d³; ties in distance go to the lower slot."""
    others = []
    for j in range(len(positions)):
        if j != i:
            diff = sub(positions[i], positions[j])
            others.append((dot(diff, diff), j))
    others.sort()  # by squared distance, then slot
    rho = (0.0, 0.0, 0.0)
    for _, j in others[: max(kappa, 0)]:
        diff = sub(positions[i], positions[j])
        d = max(norm(diff), params.distance_floor)
        rho = add(rho, scale(diff, 1.0 / d**3))
    return rho


def neighbour_velocity(world: RefWorld, positions, velocities, i: int, params: RefParams = RefParams()):
    """σ_i^e for e in action order: at the first λ ∈ 1..Λ with a UAV j in cell_i + λe,
    0.5 + ε·sign((v_i − v_j)·e)/λ; 0 if there is none. Several UAVs in that cell: the lowest slot."""
    cells = [cell_of(world, p) for p in positions]
    sigma = []
    for e in MOVES:
        value = 0.0
        for lam in range(1, params.lookahead + 1):
            target = add(cells[i], scale(e, lam))
            found = [j for j in range(len(positions)) if j != i and cells[j] == target]
            if found:
                j = found[0]
                closing = dot(sub(velocities[i], velocities[j]), e)
                value = 0.5 + params.epsilon * sign(closing) / lam
                break
        sigma.append(value)
    return sigma


def potential(p, buildings, cutoff: float = math.inf) -> float:
    """Building artificial potential field Σ_b 1/(1 + d(p, b)) (SPEC, Extension).

    With a finite cutoff R (``Params.apf_radius``, beyond SPEC): Σ_b max(0, 1/(1 + d) − 1/(1 + R)),
    whose move differences equal SPEC's wherever every building is within R.
    """
    total = 0.0
    for lo, hi in buildings:
        d = point_cuboid_distance(p, lo, hi)
        total += 1.0 / (1.0 + d) if cutoff == math.inf else max(0.0, 1.0 / (1.0 + d) - 1.0 / (1.0 + cutoff))
    return total


def potential_differences(world: RefWorld, p, cutoff: float = math.inf):
    """potential(p + e_k·e) − potential(p) for the six moves; 0 where the move leaves the world."""
    here = cell_of(world, p)
    values = []
    for e in MOVES:
        if not in_world(world, add(here, e)):
            values.append(0.0)
            continue
        there = add(p, scale(e, world.cell))
        values.append(potential(there, world.buildings, cutoff) - potential(p, world.buildings, cutoff))
    return values


def static_mask(world: RefWorld, p):
    """Hover always; a move iff its target cell is in the world and not blocked."""
    here = cell_of(world, p)
    mask = [1.0]
    for e in MOVES:
        target = add(here, e)
        mask.append(1.0 if in_world(world, target) and not cell_blocked(world, target) else 0.0)
    return mask


def observation(
    spec: str,
    world: RefWorld,
    positions,
    velocities,
    destinations,
    humans,
    human_vels,
    fleet_size: int,
    i: int,
    params: RefParams = RefParams(),
):
    """o_i: paper-24 (SPEC's 24 values in order), or pharos-v1 (paper-24 + 6 APF differences + 7 mask)."""
    p, goal = positions[i], destinations[i]
    extent = sub(world.p_max, world.p_min)
    obs = [float(i % fleet_size)]
    obs += [(p[k] - world.p_min[k]) / extent[k] for k in range(3)]
    to_goal = tuple((goal[k] - p[k]) / extent[k] for k in range(3))
    length = norm(to_goal)
    obs += [c / length for c in to_goal] if length > 0 else [0.0, 0.0, 0.0]
    obs.append(sum(abs(goal[k] - p[k]) for k in range(3)) / sum(extent))
    obs += list(repulsion(positions, i, fleet_size - 1, params))
    obs += neighbour_velocity(world, positions, velocities, i, params)
    obs += fear_features(p, velocities[i], humans, human_vels, world.cell, params)
    if spec == "pharos-v1":
        obs += potential_differences(world, p)
        obs += static_mask(world, p)
    elif spec != "paper-24":
        raise ValueError(spec)
    return obs


def global_state(world: RefWorld, observations):
    """[p_min, p_max, o_1, …, o_N]."""
    state = list(world.p_min) + list(world.p_max)
    for o in observations:
        state += list(o)
    return state


# --- pedestrians (SPEC, Entities: Humans) --------------------------------------------------


def human_step(pos, vel, lo, hi, dt: float):
    """One step of a human walking with velocity vel (no turn): leaving the box clips it to the
    box and reverses the velocity."""
    nxt = [pos[k] + vel[k] * dt for k in range(2)]
    if any(nxt[k] < lo[k] or nxt[k] > hi[k] for k in range(2)):
        return tuple(min(max(nxt[k], lo[k]), hi[k]) for k in range(2)), (-vel[0], -vel[1])
    return tuple(nxt), (vel[0], vel[1])


# --- spatial entropy (Eq. 10) --------------------------------------------------------------


def spatial_entropy(world: RefWorld, trajectory, normalised: bool = False) -> float:
    """H = −Σ_q P_q log P_q, P_q = Σ_t Σ_u 1[cell(p_u^t) = q]/|T| (divided by |U| when normalised).

    trajectory: [t][u] positions.
    """
    steps = len(trajectory)
    fleet = len(trajectory[0])
    counts: dict[tuple, int] = {}
    for positions in trajectory:
        for p in positions:
            q = cell_of(world, p)
            counts[q] = counts.get(q, 0) + 1
    h = 0.0
    for count in counts.values():
        prob = count / steps
        if normalised:
            prob /= fleet
        h -= prob * math.log(prob)
    return h
