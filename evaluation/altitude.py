"""Where a controller's fear is made: the share of Σ P^f (Eq. 2, at the post-step state, as h.f.
counts it) and of UAV-steps per altitude layer, and the share of fear made in horizontal flight,
on the development seeds of docs/evaluation/README.md.

    python -m evaluation.altitude pharos pibt pibt-high [--uavs 20]
"""

from __future__ import annotations

import argparse

import numpy as np

from airspace.fear import fear
from airspace.scenario import paper_scenario

from .controllers import make_controller
from .runner import make_env

DEV_SEEDS = (800_001, 800_002, 800_003, 800_004, 800_005)


def altitude_profile(name: str, uavs: int = 20, seeds=DEV_SEEDS, steps: int = 200) -> dict[str, np.ndarray]:
    """→ fear (Z,) and steps (Z,) per layer (shares), horizontal: the share of fear in horizontal
    flight."""
    spec = make_controller(name)
    by_z = occupancy = None
    horizontal = total = 0.0
    for seed in seeds:
        scenario = paper_scenario(uavs, seed)
        env = make_env(scenario, spec, steps)
        obs, _, mask = env.reset(scenario=scenario)
        layers = env.world.worlds[0].shape[2]
        if by_z is None:
            by_z, occupancy = np.zeros(layers), np.zeros(layers)
        for _ in range(steps):
            r = env.step(spec.control(obs, mask, env))
            obs, mask = r.obs, r.action_mask
            f = fear(env.positions, env.velocity, env.human_pos, env.human_vel, env.params)[0]
            z = env.cells[0][:, 2]
            np.add.at(by_z, z, f)
            np.add.at(occupancy, z, 1)
            flat = (env.velocity[0][:, 2] == 0) & (np.abs(env.velocity[0]).sum(1) > 0)
            horizontal += f[flat].sum()
            total += f.sum()
    return {
        "fear": by_z / max(by_z.sum(), 1e-12),
        "steps": occupancy / occupancy.sum(),
        "horizontal": np.array(horizontal / max(total, 1e-12)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controllers", nargs="+")
    parser.add_argument("--uavs", type=int, default=20)
    a = parser.parse_args()
    for name in a.controllers:
        p = altitude_profile(name, a.uavs)
        print(f"{name}: layers from the ground up (1 m each)")
        print("  fear share :", " ".join(f"{v:.2f}" for v in p["fear"]))
        print("  steps share:", " ".join(f"{v:.2f}" for v in p["steps"]))
        print(f"  fear in horizontal flight: {float(p['horizontal']):.2f}")


if __name__ == "__main__":
    main()
