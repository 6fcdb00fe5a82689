"""A figure of an imported map: the OpenStreetMap footprints next to the cuboids made of them."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .osm import ImportResult


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def plot_import(result: ImportResult, path: str | os.PathLike[str], dpi: int = 150) -> None:
    """Write a PNG: left the footprints (holes cut out) over the world box, right the cuboids seen
    from above; both coloured by building top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import PathPatch, Rectangle
    from matplotlib.path import Path as MplPath

    doc = result.map
    lo, hi = np.array(doc.world.min), np.array(doc.world.max)
    boxes = np.array([[b.min, b.max] for b in doc.buildings]).reshape(-1, 2, 3)
    tops = [f.top for f in result.footprints] + boxes[:, 1, 2].tolist()
    norm = matplotlib.colors.Normalize(vmin=0.0, vmax=max(tops))
    cmap = matplotlib.colormaps["viridis"]
    extent = hi[:2] - lo[:2]
    fig, axes = plt.subplots(
        1, 2, figsize=(13, 6.4 * max(0.5, min(2.0, extent[1] / extent[0]))), layout="constrained"
    )

    patches = []
    for f in result.footprints:
        vertices, codes = [], []
        for outer, inners in f.polygons:
            for ring, ccw in ((outer, True), *((inner, False) for inner in inners)):
                # matplotlib fills by the non-zero rule, so holes must wind against their outer ring
                ring = ring if (_signed_area(ring) > 0) == ccw else ring[::-1]
                vertices.append(ring)
                codes += [MplPath.MOVETO] + [MplPath.LINETO] * (len(ring) - 1)
        patches.append(PathPatch(MplPath(np.concatenate(vertices), codes)))
    footprints = PatchCollection(patches, cmap=cmap, norm=norm, edgecolor="black", linewidth=0.3)
    footprints.set_array(np.array([f.top for f in result.footprints]))
    axes[0].add_collection(footprints)
    axes[0].add_patch(
        Rectangle(lo[:2], *extent, fill=False, edgecolor="crimson", linestyle="--", linewidth=1.2)
    )
    axes[0].set_title(f"OpenStreetMap footprints ({len(result.footprints)} buildings meet the box)")

    order = np.argsort(boxes[:, 1, 2], kind="stable")  # taller cuboids drawn last, on top
    cuboids = PatchCollection(
        [Rectangle(b[0, :2], *(b[1, :2] - b[0, :2])) for b in boxes[order]],
        cmap=cmap,
        norm=norm,
        edgecolor=(0.0, 0.0, 0.0, 0.3),
        linewidth=0.2,
    )
    cuboids.set_array(boxes[order, 1, 2])
    axes[1].add_collection(cuboids)
    axes[1].add_patch(Rectangle(lo[:2], *extent, fill=False, edgecolor="crimson", linewidth=1.2))
    s = doc.source.summary
    axes[1].set_title(
        f"pharos.map/1: {s['cuboids']} cuboids, {s['buildings_kept']} buildings, "
        f"{s['blocked_volume_m3']:.0f} m³ blocked"
    )

    margin = 0.08 * extent
    for ax in axes:
        ax.set_xlim(lo[0] - margin[0], hi[0] + margin[0])
        ax.set_ylim(lo[1] - margin[1], hi[1] + margin[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
    origin = doc.world.origin
    fig.suptitle(
        f"{os.path.basename(str(doc.source.osm))}: box centred on {origin.lat:.6f}, {origin.lon:.6f} "
        f"({extent[0]:g} m × {extent[1]:g} m), cells of {doc.world.cell:g} m — {doc.source.attribution}"
    )
    fig.colorbar(cuboids, ax=axes, label="building top (m above ground)", shrink=0.8)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
