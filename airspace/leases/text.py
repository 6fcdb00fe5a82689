"""The lease's JSON text, written from per-axis tables of the grid's coordinates."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..params import ACTION_NAMES
from .protocol import KIND_LABELS

if TYPE_CHECKING:
    from ..world import World


def grid_number(v: float) -> str:
    """A grid coordinate as JSON (to the micrometre; -0 as 0)."""
    return repr(round(float(v), 6) + 0.0)


class LeaseWriter:
    """Lease messages (JSON text) for a tick's leases, from per-axis tables of the grid's
    coordinates: no float formatting per lease (the fan-out sends ~10^4 a second)."""

    def __init__(self, world: World, action_names: Sequence[str] = ACTION_NAMES):
        c = world.cell
        self.edges = [
            [grid_number(world.p_min[a] + k * c) for k in range(world.shape[a] + 1)] for a in range(3)
        ]
        self.mids = [
            [grid_number(world.p_min[a] + (k + 0.5) * c) for k in range(world.shape[a])] for a in range(3)
        ]
        self.kind_action = [
            [f',"kind":"{k}","action":"{a}","min":[' for a in action_names] for k in KIND_LABELS
        ]

    def texts(
        self,
        tick: int,
        now: float,
        valid_until: float,
        id_json: Sequence[str],
        versions: Sequence[int],
        kinds: Sequence[int],
        actions: Sequence[int],
        lo: np.ndarray,
        hi: np.ndarray,
        far: np.ndarray,
    ) -> list[str]:
        """One message per lease: ``{"type": "lease", "uav_id", "tick", "issued_at", "valid_from",
        "valid_until", "version", "kind", "action", "min", "max", "target"}``."""
        h0 = '{"type":"lease","uav_id":'
        h1 = (
            f',"tick":{tick},"issued_at":{now:.3f},"valid_from":{now:.3f},'
            f'"valid_until":{valid_until:.3f},"version":'
        )
        ka = self.kind_action
        (ex, ey, ez), (mx, my, mz) = self.edges, self.mids
        corners = np.concatenate([lo, hi, far], axis=1).T.tolist()  # 9 flat lists: no list per lease
        # one f-string per lease (BUILD_STRING: about half the time of %-formatting 13 fields)
        return [
            f'{h0}{u}{h1}{v}{ka[k][a]}{ex[x0]},{ey[y0]},{ez[z0]}],"max":[{ex[x1]},{ey[y1]},'
            f'{ez[z1]}],"target":[{mx[x2]},{my[y2]},{mz[z2]}]}}'
            for u, v, k, a, x0, y0, z0, x1, y1, z1, x2, y2, z2 in zip(
                id_json, versions, kinds, actions, *corners, strict=True
            )
        ]
