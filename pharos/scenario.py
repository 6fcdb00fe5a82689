"""``pharos scenario new``: write a ``pharos.scenario/1`` file without Python, on the paper's
world or on a map, for ``pharos evaluate --scenario``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

Opt = typer.Option
scenario_app = typer.Typer(help="Scenario files (pharos.scenario/1).", no_args_is_help=True)


@scenario_app.command("new")
def new(
    out: Annotated[Path, Opt("--out", help="the file to write (JSON)", show_default=False)],
    uavs: Annotated[int, Opt("--uavs", min=1, help="UAVs, each at a free cell with a destination")] = 10,
    humans: Annotated[int, Opt("--humans", min=0, help="pedestrians on the ground")] = 10,
    map: Annotated[
        Path | None,
        Opt(
            "--map",
            help="a pharos.map/1 file, e.g. maps/helsinki-block.json [default: the paper's 30×30×10 m world]",
        ),
    ] = None,
    steps: Annotated[int, Opt("--steps", min=1, help="steps of 0.1 s to simulate")] = 200,
    seed: Annotated[int, Opt("--seed", help="drives the world (paper), the placement and the walkers")] = 0,
    force: Annotated[bool, Opt("--force", help="overwrite --out if it exists")] = False,
) -> None:
    """Write a scenario: UAVs at distinct free cells with distinct destinations, pedestrians walking."""
    from airspace.generate import paper_world
    from airspace.osm import load_map
    from airspace.scenario import generate_scenario, save_scenario

    if out.exists() and not force:
        raise typer.BadParameter(f"{out} exists (--force overwrites it)", param_hint="--out")
    try:
        world = paper_world(seed) if map is None else load_map(map)
        scenario = generate_scenario(world, uavs, humans, seed, steps=steps)
    except (OSError, ValueError, RuntimeError) as e:
        typer.echo(f"pharos scenario new: {e}", err=True)
        raise typer.Exit(1) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    save_scenario(scenario, out)
    where = "the paper's world" if map is None else str(map)
    typer.echo(f"wrote {out}: {uavs} UAVs, {humans} pedestrians, {steps} steps on {where} (seed {seed})")
