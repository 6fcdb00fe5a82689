"""``pharos map import``: an OpenStreetMap file and a box → a ``pharos.map/1`` file, with
progress and a summary on the terminal (the importer itself is ``airspace.osm``)."""

from __future__ import annotations

import math
import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from airspace.osm import ImportResult

map_app = typer.Typer(help="Real city maps from OpenStreetMap.", no_args_is_help=True)


@map_app.callback()
def _maps() -> None:
    """Real city maps from OpenStreetMap (a group, so that ``import`` stays a subcommand)."""


def _num(v: float) -> str:
    """A float as the shortest text that reads back as the same float."""
    text = repr(float(v))
    return text[:-2] if text.endswith(".0") else text


@map_app.command("import")
def import_command(
    osm: Annotated[Path, typer.Option(help="OpenStreetMap file (.osm or .osm.pbf)")],
    out: Annotated[Path, typer.Option(help="map file to write, e.g. maps/NAME.json")],
    bbox: Annotated[str | None, typer.Option(help="S,W,N,E in degrees")] = None,
    center: Annotated[str | None, typer.Option(help="LAT,LON of the box centre (with --size)")] = None,
    size: Annotated[str | None, typer.Option(help="WxH metres east × north (with --center)")] = None,
    cell: Annotated[float, typer.Option(help="cell edge, metres")] = 1.0,
    height_default: Annotated[
        float, typer.Option(help="top of a building with no height or levels, m")
    ] = 10.0,
    level_height: Annotated[float, typer.Option(help="metres per storey (building:levels)")] = 3.0,
    max_height: Annotated[
        float, typer.Option(help="highest top of the world box, m; taller buildings are cut")
    ] = 60.0,
    headroom: Annotated[float, typer.Option(help="airspace kept above the tallest building, m")] = 10.0,
    alt: Annotated[
        float, typer.Option(help="WGS84 ellipsoidal height of the ground at the box centre, m")
    ] = 0.0,
    plot: Annotated[Path | None, typer.Option(help="also draw the map next to its footprints (PNG)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress output")] = False,
) -> None:
    """Import the buildings inside a box of an OpenStreetMap file as a pharos.map/1 file."""
    from rich.console import Console  # (rich and the importer load with this command, not with `pharos`)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
    )

    from airspace.osm import (
        HeightRules,
        ImportOptions,
        MapImportError,
        box_from_bbox,
        box_from_centre,
        import_map,
        save_map,
    )

    err = Console(stderr=True, soft_wrap=True)
    try:
        options = ImportOptions(cell, HeightRules(height_default, level_height), max_height, headroom)
        options.check()
        if not math.isfinite(alt):
            raise MapImportError(f"--alt: must be a finite number of metres, got {alt}")
        if bbox is not None and (center is not None or size is not None):
            raise MapImportError("give either --bbox or --center with --size, not both")
        if bbox is not None:
            box = box_from_bbox(bbox, cell, alt)
            where = ["--bbox", bbox.replace(" ", "")]
        elif center is not None and size is not None:
            box = box_from_centre(center, size, cell, alt)
            where = ["--center", f"{_num(box.centre.lat)},{_num(box.centre.lon)}"]
            where += ["--size", f"{_num(box.width)}x{_num(box.depth)}"]
        else:
            raise MapImportError("give the box as --bbox S,W,N,E or as --center LAT,LON with --size WxH")
        args = ["pharos", "map", "import", "--osm", str(osm), *where, "--out", str(out)]
        args += ["--cell", _num(cell), "--height-default", _num(height_default)]
        args += ["--level-height", _num(level_height), "--max-height", _num(max_height)]
        args += ["--headroom", _num(headroom), "--alt", _num(alt)]
        if plot is not None:
            args += ["--plot", str(plot)]
        progress = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=err,
            disable=quiet,
            transient=False,
        )
        with progress:
            result = import_map(osm, box, options, command=shlex.join(args), progress=progress)
        for warning in result.warnings:
            err.print(f"[yellow]warning:[/yellow] {warning}", highlight=False)
        try:
            save_map(result.map, out)
            if plot is not None:
                from airspace.plot_map import plot_import

                plot_import(result, plot)
        except OSError as e:
            raise MapImportError(f"cannot write {e.filename or out}: {e.strerror or e}") from None
    except MapImportError as e:
        err.print(f"[red]error:[/red] {e}", highlight=False)
        raise typer.Exit(1) from None
    _print_summary(result, out, plot)


def _print_summary(result: ImportResult, out: Path, plot: Path | None) -> None:
    from rich.console import Console
    from rich.table import Table

    s = result.summary
    table = Table(title=f"{out}", show_header=False, title_justify="left")
    table.add_row("buildings read", f"{s['buildings_read']} ({s['buildings_broken']} without valid geometry)")
    table.add_row("in the box", str(s["buildings_in_box"]))
    table.add_row("kept", f"{s['buildings_kept']} (top from {_counts(s['top_from'])})")
    if s["unusable_tags"]:
        table.add_row("unusable tags", _counts(s["unusable_tags"]))
    table.add_row("cuboids", str(s["cuboids"]))
    table.add_row("world cells", " × ".join(map(str, s["world_cells"])))
    w = result.map.world
    table.add_row("world box", f"{list(w.min)} – {list(w.max)} m")
    table.add_row("blocked volume", f"{s['blocked_volume_m3']:,.0f} m³ ({s['blocked_cells']} cells)")
    table.add_row("import time", f"{s['seconds']:.2f} s")
    if plot is not None:
        table.add_row("plot", str(plot))
    Console().print(table, highlight=False)


def _counts(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"
