"""The exclusive-space lease protocol: one set of rules for the service, training and evaluation.

A *lease* is a cuboid of cells ``[lo, hi)`` that only its UAV may occupy from its issue until
``valid_until``; its *far cell* is where the UAV is to be at the end of the step. The rules
(``docs/protocol.md`` writes them out for integrators):

* **Reservation.** A lease is valid for ``lease_ticks`` tick periods, and while it is valid its
  cells are reserved for its holder: no other UAV's new lease may contain them. So any two leases
  valid at the same moment are disjoint, provided every UAV stays inside its own.
* **Stale → contingency.** A UAV silent for ``stale_ticks`` ticks gets a *contingency* volume: its
  last lease grown once by up to ``contingency_margin`` metres per face into free cells, with the
  target it had, which everyone else avoids until a report names it (a report naming an older
  lease may predate it; a legacy report without ``lease_version`` ends it at once).
* **Reserved-cell action mask.** A move whose target cell is reserved for another UAV is off the
  table, for the policy (it is in the observation) and for the shield alike.
* **Compliance.** A report complies when it lies inside the lease it names (the box widened by
  ``TOL``); naming none, inside one of the UAV's newest leases.
* **Closed cells.** Cells of an active constraint are held by ``Reservations.CLOSED``: no move
  leads into one, except a UAV's inside it, and that only to a cell nearer the outside (``closures``).
* **Zones.** With several owners, each ticks its zones; along a boundary a cell may be taken
  only by the one zone that every owner's published leases give it to (``zones``).
* **The client rule** (``LeaseFollower``): adopt a newer lease only from inside it and only if its
  target can be reached before it lapses; fly straight to the target, clamped to the box; hold
  once the lease has lapsed. Every report then lies inside the lease it names.

Everything here is batch-first numpy except the few scalar functions a client or a single
report needs; ``tests/test_leases.py`` checks the fast versions against scalar references.
Import from the package; its modules: ``protocol`` (constants, kinds, states, ``Timing``),
``boxes`` (cells ↔ metres, containment, WGS84), ``client`` (the client rule), ``table`` (the
server's lease table and compliance), ``reservations`` (and the reserved-cell mask),
``contingency``, ``check`` (the independent overlap check), ``closures`` (constraints' closed
cells and the way out), ``zones`` (tiles, boundary permissions, snapshots) and ``text`` (the
lease's JSON).
"""

from __future__ import annotations

from .boxes import (
    box_cells,
    box_metres,
    clamp,
    contains,
    contains_one,
    cuboid_keys,
    move_box,
    wgs84_footprint,
    widened,
    widened_one,
)
from .check import Cover, check_cover
from .client import LeaseFollower, LeaseLike, LeaseMessage, may_adopt
from .closures import NO_WAY_OUT, Closures, Volume, volume_cells
from .contingency import Contingencies, grow_box
from .protocol import (
    HISTORY_DEPTH,
    KIND_LABELS,
    SIM_MAX_SPEED,
    STATE_LABELS,
    TOL,
    UNNAMED_DEPTH,
    LeaseKind,
    Timing,
    UAVState,
)
from .reservations import Reservations, reserved_moves, small_box
from .table import LeaseTable
from .text import LeaseWriter, grid_number
from .zones import CONTESTED, Frontier, Tiling, ZoneSnapshot

__all__ = [
    "CONTESTED",
    "Closures",
    "Contingencies",
    "Cover",
    "Frontier",
    "HISTORY_DEPTH",
    "KIND_LABELS",
    "LeaseFollower",
    "LeaseKind",
    "LeaseLike",
    "LeaseMessage",
    "LeaseTable",
    "LeaseWriter",
    "NO_WAY_OUT",
    "Reservations",
    "SIM_MAX_SPEED",
    "STATE_LABELS",
    "TOL",
    "Tiling",
    "Timing",
    "UAVState",
    "UNNAMED_DEPTH",
    "Volume",
    "ZoneSnapshot",
    "box_cells",
    "box_metres",
    "check_cover",
    "clamp",
    "contains",
    "contains_one",
    "cuboid_keys",
    "grid_number",
    "grow_box",
    "may_adopt",
    "move_box",
    "reserved_moves",
    "small_box",
    "wgs84_footprint",
    "widened",
    "volume_cells",
    "widened_one",
]
