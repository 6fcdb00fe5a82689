"""Per-cell grids over flat keys whose memory follows what is there, not the world's volume.

A world's static grids and the scratch grids of a decision are read and written by flat keys of
the padded grid (see ``world.py``). As dense arrays they cost bytes per cell of the whole box:
450 MB for a 500 m × 500 m district at 1 m cells, tens of GB for a city. Large worlds keep them
here instead, behind the same indexing (``grid[keys]`` of any shape, ``grid[key]`` for one key):

* ``BitGrid``: a read-only bool grid, one bit per cell (blocked, outside, destination-eligible),
  its runs of bytes that repeat stored once in a large world.
* ``SegmentGrid``: a read-only numeric grid cut into segments of 2**shift consecutive keys (a
  run along z, the fastest axis); a table maps each segment to a row of stored values, and every
  segment that is all zero shares row 0, so free air far from buildings costs 4 bytes per
  segment, and segments that hold the same values share a row. A read is one gather more than
  a dense one: ``data[table[k >> s] + (k & mask)]``.
* ``ScratchGrid``: a writable grid with a fill value whose runs of keys are allocated on first
  write, kept for the next decision up to a bound, and given back beyond it: it holds what
  recent decisions wrote, not the volume.
* ``CountGrid``: small counts (building hits at cell centres) as a few bit layers.
* ``KeyCounts``: counts for the few keys counted (sorted keys and their counts).
* ``KeySet``: the sorted keys of a ``BitGrid``'s set cells (free cells, destination cells) without
  listing them: its length, and the i-th key, from per-column counts.

Small worlds keep plain numpy arrays (faster, and the training's worlds are small); ``scratch``,
``add_at``, ``minimum_at`` and ``reset`` work on both. A large world's derived grids are kept on
disk between runs (``cache_dir``) and memory-mapped when it is loaded again.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

#: Segments of 2**SHIFT keys, unless a grid says otherwise.
SHIFT = 4

#: A compact ``BitGrid`` keeps its bytes in rows of 2**BYTES_SHIFT (512 cells).
BYTES_SHIFT = 6

#: Worlds (and scratch grids) of at most this many cells stay dense numpy arrays.
DENSE_LIMIT = 2_000_000
#: A ``ScratchGrid`` allocates runs of 2**SCRATCH_SHIFT keys: a small table (4 bytes per 64
#: cells); a UAV's cell and its neighbours along z mostly share a run.
SCRATCH_SHIFT = 6
#: A ``ScratchGrid`` keeps its runs allocated from one decision to the next up to this many
#: cells (4 MB of int64), and gives them all back beyond.
SCRATCH_KEEP = 1 << 19


class BitGrid:
    """A read-only bool grid of ``size`` cells, packed 8 cells a byte (little-endian bit order):
    its bytes a numpy array, or a ``SegmentGrid`` of them (``BitGrid.compact``), where the runs
    of bytes that repeat (free air, the padding, the inside of a building) are stored once."""

    def __init__(self, size: int, bits: np.ndarray | SegmentGrid):
        self.size, self.bits = size, bits
        self.dtype = np.dtype(bool)
        # (one key at a time: Python ints, no numpy scalars)
        if isinstance(bits, SegmentGrid):
            self._table, self._bytes, self._shift = memoryview(bits.table), memoryview(bits.data), bits.shift
        else:
            self._table, self._bytes = None, memoryview(bits)

    def __getstate__(self) -> dict:
        return {"size": self.size, "bits": self.bits}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["size"], state["bits"])

    @staticmethod
    def pack(part: np.ndarray) -> np.ndarray:
        """One run of consecutive cells (a multiple of 8 long, but for the last) as bits:
        ``BitGrid(size, np.concatenate(packed runs))``."""
        return np.packbits(part.reshape(-1), bitorder="little")

    @staticmethod
    def compact(bits: np.ndarray) -> SegmentGrid:
        """The bytes of a bit grid as rows of 2**BYTES_SHIFT, each distinct row stored once:
        ``BitGrid(size, BitGrid.compact(bits))`` reads as ``BitGrid(size, bits)``."""
        build = SegmentBuilder(len(bits), np.uint8, BYTES_SHIFT)
        build.add(0, bits)
        return build.done()

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        return self.bits.nbytes

    def __getitem__(self, keys):
        if isinstance(keys, (int, np.integer)):
            k = int(keys)
            at = k >> 3
            if self._table is not None:
                at = self._table[at >> self._shift] + (at & ((1 << self._shift) - 1))
            return bool((self._bytes[at] >> (k & 7)) & 1)
        keys = np.asarray(keys)
        at, data = keys >> 3, self.bits
        if self._table is not None:
            at, data = data.table[at >> self._shift] + (at & ((1 << self._shift) - 1)), data.data
        return ((data[at] >> (keys & 7).astype(np.uint8)) & np.uint8(1)).view(bool)


class SegmentGrid:
    """A read-only numeric grid of ``size`` cells: ``table`` (segments of 2**shift keys) → where
    the segment's row starts in ``data`` (so a read adds, and shifts nothing); row 0 (all zero)
    stands for every segment that is all zero."""

    def __init__(self, size: int, table: np.ndarray, data: np.ndarray, shift: int = SHIFT):
        self.size, self.table, self.data, self.shift = size, table, data, shift
        self.dtype = data.dtype

    @staticmethod
    def pack(part: np.ndarray, shift: int = SHIFT) -> tuple[np.ndarray, np.ndarray]:
        """One run of consecutive cells (a multiple of 2**shift long, but for the last) as
        (which of its segments are stored, their rows)."""
        part, n = part.reshape(-1), 1 << shift
        if len(part) % n:
            part = np.concatenate([part, np.zeros(-len(part) % n, dtype=part.dtype)])
        seg = part.reshape(-1, n)
        words = _words(seg)
        used = words[:, 0] != 0
        for j in range(1, words.shape[1]):  # (by columns: a reduction along rows this short is slow)
            used |= words[:, j] != 0
        return used, np.take(seg, np.flatnonzero(used), axis=0)  # (faster than seg[used])

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        return self.table.nbytes + self.data.nbytes

    def __getitem__(self, keys):
        shift, mask = self.shift, (1 << self.shift) - 1
        if isinstance(keys, (int, np.integer)):
            k = int(keys)
            return self.data[int(self.table[k >> shift]) + (k & mask)]
        keys = np.asarray(keys)
        return self.data[self.table[keys >> shift] + (keys & mask)]


class SegmentBuilder:
    """Makes a ``SegmentGrid`` from consecutive runs of its cells, holding only what is stored
    (the rows of each run, joined once done). The segments of a run that hold the same values
    (beside a wall, a building's field repeats along it) share one row."""

    def __init__(self, size: int, dtype, shift: int = SHIFT):
        self.size, self.shift = size, shift
        nseg = -(-size // (1 << shift))
        self.table = np.zeros(nseg, dtype=np.int32 if (nseg + 1) << shift < 2**31 else np.int64)
        self.rows = [np.zeros((1, 1 << shift), dtype=dtype)]  # row 0: all zero
        self.used = 1 << shift

    def add(self, start: int, part: np.ndarray) -> None:
        """The run of cells from key ``start`` (a multiple of 2**shift)."""
        stored, rows = SegmentGrid.pack(part, self.shift)
        first = _first_equal(rows)
        kept = np.flatnonzero(first == np.arange(len(rows)))
        row = np.zeros(len(rows), dtype=np.int64)  # where each kept row goes, from ``used`` on
        row[kept] = np.arange(len(kept)) << self.shift
        self.table[(start >> self.shift) + np.flatnonzero(stored)] = self.used + row[first]
        self.rows.append(np.take(rows, kept, axis=0))
        self.used += len(kept) << self.shift

    def done(self) -> SegmentGrid:
        data, self.rows = np.concatenate(self.rows).reshape(-1), []
        return SegmentGrid(self.size, self.table, data, self.shift)


def _words(rows: np.ndarray) -> np.ndarray:
    """(R, w) the bits of each row of ``rows`` (R, n) as unsigned integers (a view)."""
    width = math.gcd(rows.shape[1] * rows.itemsize, 8)
    return np.ascontiguousarray(rows).view(f"u{width}")


def _first_equal(rows: np.ndarray) -> np.ndarray:
    """(R,) for each row of ``rows`` (R, n), the first row with the same bits (or itself): rows
    whose bits hash alike are grouped by a sort, and each is checked against the first of its
    group, so a hash collision costs a row stored twice, never a wrong value."""
    r, words = len(rows), _words(rows).astype(np.uint64, copy=False)
    if r == 0:
        return np.zeros(0, dtype=np.intp)
    low = np.uint64((1 << r.bit_length()) - 1)  # the row, under the hash's top bits
    key = np.sort((_hash(words) & ~low) | np.arange(r, dtype=np.uint64))  # by hash, then by row
    h = key & ~low
    start = np.flatnonzero(np.concatenate([[True], h[1:] != h[:-1]]))
    first = np.empty(r, dtype=np.intp)
    first[(key & low).astype(np.intp)] = np.repeat(
        (key[start] & low).astype(np.intp), np.diff(start, append=r)
    )
    same, theirs = np.ones(r, dtype=bool), np.take(words, first, axis=0)  # (mostly recent rows)
    for j in range(words.shape[1]):
        same &= theirs[:, j] == words[:, j]
    first[~same] = np.flatnonzero(~same)
    return first


def _hash(words: np.ndarray) -> np.ndarray:
    """(R,) uint64 a hash of each row of ``words`` (R, w) uint64, in its top bits most."""
    h = np.zeros(len(words), dtype=np.uint64)
    for j in range(words.shape[1]):  # (a multiply after each word: its bits reach the top ones)
        h ^= words[:, j]
        h *= np.uint64(0x9E3779B97F4A7C15)
    return h


class CountGrid:
    """A read-only grid of small counts (0 almost everywhere) as bit layers: the count at a cell
    is how many layers have its bit set (layer j: count > j)."""

    def __init__(self, size: int, layers: list[BitGrid], dtype):
        self.size, self.layers, self.dtype = size, layers, np.dtype(dtype)

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        return sum(layer.nbytes for layer in self.layers)

    def __getitem__(self, keys):
        if isinstance(keys, (int, np.integer)):
            return self.dtype.type(sum(layer[keys] for layer in self.layers))
        out = np.zeros(np.shape(keys), dtype=self.dtype)
        for layer in self.layers:
            out += layer[keys]
        return out


class ScratchGrid:
    """A writable grid of ``size`` cells, ``fill`` wherever nothing was written since the last
    ``reset``; memory for the runs written only (numpy-style reads and writes by keys)."""

    def __init__(self, size: int, fill, dtype, shift: int = SCRATCH_SHIFT, keep: int = SCRATCH_KEEP):
        self.size, self.dtype, self.shift, self.keep = size, np.dtype(dtype), shift, keep
        self.fill = self.dtype.type(fill)
        #: where each run's row starts in ``data`` (0: the fill row, not written)
        self.table = np.zeros(-(-size // (1 << shift)), dtype=np.int32 if size < 2**31 else np.int64)
        self.data = np.full(64 << shift, self.fill, dtype=self.dtype)
        self.rows = 1  # row 0: the fill, never written
        self._segments: list[np.ndarray] = []  # the runs allocated
        self._written: list[np.ndarray] = []  # where in ``data`` cells were written

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        return self.table.nbytes + self.data.nbytes

    def _at(self, keys: np.ndarray, write: bool) -> np.ndarray:
        shift = self.shift
        seg = keys >> shift
        row = self.table[seg]
        if write:
            new = row == 0
            if new.any():
                self._allocate(seg[new])
                row = self.table[seg]
        at = row + (keys & ((1 << shift) - 1))
        if write:
            self._written.append(at)
        return at

    def _allocate(self, segments: np.ndarray) -> None:
        """Rows for ``segments`` (repeats allowed): each distinct one is found as the last of its
        repeats to mark the table, a scatter and a gather instead of a sort."""
        mark = -1 - np.arange(len(segments), dtype=self.table.dtype)
        self.table[segments] = mark
        segments = segments[self.table[segments] == mark]
        need = (self.rows + len(segments)) << self.shift
        if need > len(self.data):  # (in place: nothing keeps a view of ``data``)
            old = len(self.data)
            self.data.resize(max(need, 2 * old), refcheck=False)
            self.data[old:] = self.fill
        self.table[segments] = (
            np.arange(self.rows, self.rows + len(segments), dtype=self.table.dtype) << self.shift
        )
        self.rows += len(segments)
        self._segments.append(segments)

    def __getitem__(self, keys):
        if isinstance(keys, (int, np.integer)):
            k, shift = int(keys), self.shift
            return self.data[int(self.table[k >> shift]) + (k & ((1 << shift) - 1))]
        return self.data[self._at(np.asarray(keys), False)]

    def __setitem__(self, keys, values) -> None:
        at = self._at(np.asarray(keys), True)  # (first: it may grow ``data``)
        self.data[at] = values

    def reset(self) -> None:
        """Every cell back to the fill: the cells written since the last reset are written over
        and their runs stay allocated (the next decision mostly writes the same runs: the UAVs
        moved a cell, a constraint's cells are held again), unless more than ``keep`` cells are
        allocated: then all are given back."""
        if self.rows << self.shift > self.keep:
            self.release()
            return
        for at in self._written:
            self.data[at] = self.fill
        self._written.clear()

    def release(self) -> None:
        """Every cell back to the fill, and every run given back (the runs not written since the
        last reset hold the fill already)."""
        for at in self._written:
            self.data[at] = self.fill
        self._written.clear()
        for segments in self._segments:
            self.table[segments] = 0
        self._segments.clear()
        self.rows = 1


class KeyCounts:
    """Counts per key for the keys counted only (e.g. UAV-steps per cell over a window of ticks):
    their keys sorted, and their counts; reads and writes by arrays of distinct keys, as a zeroed
    dense array would take them, and a key whose count falls to 0 is forgotten."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, dtype=np.int64)
        self.counts = np.zeros(0, dtype=np.int64)

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not len(self.keys):
            return np.zeros(keys.shape, dtype=np.int64), np.zeros(keys.shape, dtype=bool)
        at = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return at, self.keys[at] == keys

    def __getitem__(self, keys: np.ndarray) -> np.ndarray:
        at, found = self._find(np.asarray(keys))
        return np.where(found, self.counts[at], 0) if len(self.keys) else np.zeros(found.shape, np.int64)

    def __setitem__(self, keys: np.ndarray, values) -> None:
        keys = np.asarray(keys)
        values = np.broadcast_to(np.asarray(values, dtype=np.int64), keys.shape)
        at, found = self._find(keys)
        self.counts[at[found]] = values[found]
        new = ~found & (values != 0)
        if new.any():
            order = np.argsort(keys[new])
            added, value = keys[new][order], values[new][order]
            where = np.searchsorted(self.keys, added)
            self.keys, self.counts = np.insert(self.keys, where, added), np.insert(self.counts, where, value)
        if np.any(values[found] == 0):
            keep = self.counts != 0
            self.keys, self.counts = self.keys[keep], self.counts[keep]

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.counts.nbytes


def scratch(size: int, fill, dtype, dense: bool | None = None):
    """A scratch grid of ``size`` cells filled with ``fill``: a numpy array where ``dense`` (by
    default: at most ``DENSE_LIMIT`` cells), else a ``ScratchGrid``."""
    if dense if dense is not None else size <= DENSE_LIMIT:
        return np.full(size, fill, dtype=dtype)
    return ScratchGrid(size, fill, dtype)


def add_at(grid, keys: np.ndarray, values) -> None:
    """``np.add.at`` on a scratch grid of either kind."""
    if isinstance(grid, ScratchGrid):
        at = grid._at(np.asarray(keys), True)  # (first: it may grow ``data``)
        np.add.at(grid.data, at, values)
    else:
        np.add.at(grid, keys, values)


def minimum_at(grid, keys: np.ndarray, values) -> None:
    """``np.minimum.at`` on a scratch grid of either kind."""
    if isinstance(grid, ScratchGrid):
        at = grid._at(np.asarray(keys), True)  # (first: it may grow ``data``)
        np.minimum.at(grid.data, at, values)
    else:
        np.minimum.at(grid, keys, values)


def reset(grid, written, fill) -> None:
    """Every cell of a scratch grid back to ``fill``; ``written``: the key arrays written since it
    was last reset."""
    if isinstance(grid, ScratchGrid):
        grid.reset()  # (it knows where it was written)
    else:
        for keys in written:
            grid[keys] = fill


class KeySet:
    """The sorted keys of the set cells of ``members`` (a ``BitGrid`` over columns of ``depth``
    consecutive keys; of its clear cells where ``invert``), read like the array of them: ``len``,
    ``keys[i]`` for integer arrays i, and ``np.asarray(keys)`` to list them all. ``start``: where
    each column's keys start (``KeySet.starts``)."""

    def __init__(self, members: BitGrid, depth: int, start: np.ndarray, dtype, invert: bool = False):
        self.members, self.depth, self.dtype, self.invert = members, depth, np.dtype(dtype), invert
        self.start = start

    @staticmethod
    def starts(counts: np.ndarray) -> np.ndarray:
        """Where each column's keys start in the set (and, last, its length) from their counts."""
        start = np.zeros(len(counts) + 1, dtype=np.int32 if counts.sum() < 2**31 else np.int64)
        np.cumsum(counts, out=start[1:])
        return start

    def __len__(self) -> int:
        return int(self.start[-1])

    @property
    def nbytes(self) -> int:
        return self.start.nbytes + (0 if self.invert else self.members.nbytes)

    def _member(self, keys: np.ndarray) -> np.ndarray:
        m = self.members[keys]
        return ~m if self.invert else m

    def __getitem__(self, i) -> np.ndarray:
        i = np.asarray(i, dtype=np.int64)
        if np.any((i < 0) | (i >= len(self))):
            raise IndexError("key set index out of range")
        column = np.searchsorted(self.start, i, side="right") - 1
        nth = i - self.start[column]
        cells = column[..., None] * self.depth + np.arange(self.depth)
        upto = np.cumsum(self._member(cells), axis=-1)
        return (column * self.depth + np.argmax(upto > nth[..., None], axis=-1)).astype(self.dtype)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        step, n = 1 << 22, len(self.members)
        parts = [
            start + np.flatnonzero(self._member(np.arange(start, min(start + step, n))))
            for start in range(0, n, step)
        ]
        return np.concatenate(parts).astype(dtype or self.dtype)


def cache_dir() -> Path | None:
    """Where derived grids are kept between runs: ``$PHAROS_GRID_CACHE`` (empty: nowhere), by
    default ``~/.cache/pharos/grids``."""
    where = os.environ.get("PHAROS_GRID_CACHE")
    if where is None:
        return Path.home() / ".cache" / "pharos" / "grids"
    return Path(where) if where else None


def cache_key(*parts: bytes) -> str:
    return hashlib.sha256(b"\0".join(hashlib.sha256(p).digest() for p in parts)).hexdigest()


def load_cached(key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key``, memory-mapped read-only (pages are read, and shared by
    every process of the machine that maps them, only where they are used), or None."""
    root = cache_dir()
    if root is None or not (root / key).is_dir():
        return None
    try:
        return {f.stem: np.load(f, mmap_mode="r") for f in (root / key).glob("*.npy")}
    except (OSError, ValueError):
        return None


def store_cached(key: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` under ``key`` (written aside, then renamed: a reader sees all or nothing;
    of two processes storing at once, one wins). Failing to store is no error: it is a cache."""
    root = cache_dir()
    if root is None:
        return
    try:
        root.mkdir(parents=True, exist_ok=True)
        aside = Path(tempfile.mkdtemp(dir=root, prefix=".part-"))
        for name, a in arrays.items():
            np.save(aside / f"{name}.npy", a)
        try:
            aside.rename(root / key)
        except OSError:  # stored meanwhile by another process
            shutil.rmtree(aside, ignore_errors=True)
    except OSError:
        pass
