"""Procedural worlds: the paper's 30 m × 30 m × 10 m setting and larger street-grid cities."""

from __future__ import annotations

import numpy as np

from .params import DEFAULT_PARAMS, Params
from .world import World


def paper_world(
    seed: int | np.random.Generator,
    num_buildings: int = 10,
    size: tuple[int, int, int] = (30, 30, 10),
    params: Params = DEFAULT_PARAMS,
) -> World:
    """The paper's setting: a small box with cell-aligned buildings of 2–5 m footprint.

    Buildings stop at least 2 m below the ceiling, so the free airspace is always connected.
    """
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    w = rng.integers(2, 6, size=(num_buildings, 2))
    h = rng.integers(3, max(4, sz - 1), size=num_buildings)
    x = rng.integers(0, sx - w[:, 0] + 1)
    y = rng.integers(0, sy - w[:, 1] + 1)
    lo = np.stack([x, y, np.zeros(num_buildings, dtype=int)], axis=-1)
    hi = lo + np.stack([w[:, 0], w[:, 1], np.minimum(h, sz - 2)], axis=-1)
    return World((0, 0, 0), size, 1.0, np.stack([lo, hi], axis=1).astype(float), params=params)


def city_world(
    seed: int | np.random.Generator,
    size: tuple[int, int, int] = (300, 300, 60),
    block: int = 30,
    street: int = 10,
    params: Params = DEFAULT_PARAMS,
) -> World:
    """A street grid: blocks of ``block − street`` metres, each split into 1–4 towers 8–45 m tall."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    boxes = []
    for bx in range(0, sx - block + 1, block):
        for by in range(0, sy - block + 1, block):
            x0, y0, edge = bx + street // 2, by + street // 2, block - street
            split_x = rng.integers(0, 2) == 1
            split_y = rng.integers(0, 2) == 1
            xs = (
                [(x0, x0 + edge)]
                if not split_x
                else [(x0, x0 + edge // 2 - 1), (x0 + edge // 2 + 1, x0 + edge)]
            )
            ys = (
                [(y0, y0 + edge)]
                if not split_y
                else [(y0, y0 + edge // 2 - 1), (y0 + edge // 2 + 1, y0 + edge)]
            )
            for xa, xb in xs:
                for ya, yb in ys:
                    height = int(rng.integers(8, min(46, sz - 5)))
                    boxes.append([[xa, ya, 0], [xb, yb, height]])
    return World((0, 0, 0), size, 1.0, np.array(boxes, dtype=float), params=params)
