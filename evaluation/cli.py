"""``pharos evaluate``: one scenario × one controller, or ``pharos evaluate paper`` for Table 2.

Hooked into the ``pharos`` console script as ``app.add_typer(evaluate_app, name="evaluate")``;
also runnable alone as ``python -m evaluation.cli ...``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

evaluate_app = typer.Typer(
    help="Evaluate controllers on scenarios: trajectory.jsonl + metrics.json; `paper` for Table 2.",
    invoke_without_command=True,
)


@evaluate_app.callback()
def evaluate(
    ctx: typer.Context,
    scenario: Annotated[Path | None, typer.Option(help="a pharos.scenario/1 file")] = None,
    controller: Annotated[
        str,
        typer.Option(
            help="pharos, route, astar, ipopt, greedy, hover, pibt, pibt-fear, pibt-high, pibt-route "
            "(+ :key=value options)"
        ),
    ] = "pharos",
    model: Annotated[Path | None, typer.Option(help="ONNX model (pharos) (default: the shipped one)")] = None,
    steps: Annotated[int | None, typer.Option(help="steps to simulate (default: the scenario's)")] = None,
    seed: Annotated[int | None, typer.Option(help="simulation seed (default: the scenario's)")] = None,
    out: Annotated[Path | None, typer.Option(help="DIR for trajectory.jsonl and metrics.json")] = None,
) -> None:
    """Run one scenario with one controller and print its metrics."""
    if ctx.invoked_subcommand is not None:
        return
    if scenario is None or out is None:
        raise typer.BadParameter("--scenario and --out are required (or use `pharos evaluate paper`)")
    from rich.progress import Progress

    from airspace.scenario import ScenarioError, load_scenario

    from .controllers import make_controller
    from .runner import run

    try:
        sc = load_scenario(scenario)
    except (ScenarioError, OSError) as e:
        raise typer.BadParameter(str(e), param_hint="--scenario") from None
    try:
        spec = make_controller(controller, model)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--controller") from None
    total = sc.steps if steps is None else steps
    with Progress(transient=True) as bar:
        task = bar.add_task(f"{controller} on {scenario.name}", total=total)
        result = run(sc, spec, steps, seed, out, str(scenario), progress=lambda t: bar.advance(task))
    typer.echo(json.dumps(result.metrics, indent=2))
    typer.echo(f"wrote {out / 'trajectory.jsonl'} and {out / 'metrics.json'}", err=True)


@evaluate_app.command("paper")
def paper(
    out: Annotated[Path, typer.Option(help="DIR for table.md, table.csv, runs.json and the plots")],
    seeds: Annotated[int, typer.Option(help="held-out scenario seeds per fleet size (at most 5)")] = 5,
    fleets: Annotated[str, typer.Option(help="fleet sizes")] = "10,20,30",
    controllers: Annotated[str, typer.Option(help="controllers to compare")] = "",
    model: Annotated[Path | None, typer.Option(help="ONNX model for pharos")] = None,
    steps: Annotated[int, typer.Option(help="steps per episode")] = 200,
    scenario_seeds: Annotated[
        str, typer.Option(help="other scenario seeds instead of the held-out ones (development)")
    ] = "",
    jobs: Annotated[
        int,
        typer.Option(
            min=1, help="processes for the (controller, fleet) cases; times per step then share the cores"
        ),
    ] = 1,
) -> None:
    """The paper's setting (30×30×10 m, 10 buildings, 10 humans; 10/20/30 UAVs) with every
    controller → a table in the shape of Table 2, as Markdown and CSV, and the plots."""
    from airspace.scenario import EVAL_SEEDS

    from .paper import run_paper

    names = [c for c in controllers.split(",") if c] or None
    other = [int(s) for s in scenario_seeds.split(",") if s] or None
    if other and set(other) & set(EVAL_SEEDS):
        raise typer.BadParameter("these are held-out seeds; leave --scenario-seeds out for them")
    table = run_paper(
        out,
        [int(n) for n in fleets.split(",")],
        seeds,
        names,
        model=model,
        steps=steps,
        echo=typer.echo,
        scenario_seeds=other,
        jobs=jobs,
    )
    typer.echo(table)


@evaluate_app.command("compare")
def compare(
    models: Annotated[str, typer.Option(help="comma-separated ONNX models; the first is the baseline")],
    out: Annotated[Path, typer.Option(help="DIR for compare.md and compare.json")],
    scenarios: Annotated[int, typer.Option(help="held-out scenarios per fleet size", min=2)] = 40,
    fleets: Annotated[str, typer.Option(help="fleet sizes")] = "10,20,30",
    steps: Annotated[int, typer.Option(help="steps per episode")] = 200,
) -> None:
    """Models side by side on the same held-out scenarios of the paper's setting: each metric's
    paired difference from the first model with its 95% CI, and whether it is worse or better at a
    familywise 95% (Bonferroni over one model's comparisons; not across several models)."""
    from .compare import run_compare

    names = [m for m in models.split(",") if m]
    if len(names) < 2:
        raise typer.BadParameter("give at least two models", param_hint="--models")
    for m in names:
        if not Path(m).is_file():
            raise typer.BadParameter(f"{m}: no such file", param_hint="--models")
    fleet_sizes = [int(n) for n in fleets.split(",")]
    typer.echo(run_compare(out, names, fleet_sizes, scenarios, steps, echo=typer.echo))


@evaluate_app.command("scale")
def scale(
    out: Annotated[Path, typer.Option(help="DIR for scenario.json, CONTROLLER/metrics.json, scale.md")],
    uavs: Annotated[int, typer.Option(help="UAVs")] = 1000,
    humans: Annotated[int, typer.Option(help="pedestrians")] = 1000,
    steps: Annotated[int, typer.Option(help="steps")] = 200,
    seed: Annotated[int, typer.Option(help="city and scenario seed")] = 7,
    controllers: Annotated[str, typer.Option(help="controllers to compare")] = "pharos,greedy",
    model: Annotated[Path | None, typer.Option(help="ONNX model for pharos")] = None,
    trajectory: Annotated[bool, typer.Option(help="also write each trajectory.jsonl (large)")] = False,
) -> None:
    """The scale run: a generated 300 m city with 1,000 UAVs and 1,000 humans."""
    from .paper import run_scale

    names = [c for c in controllers.split(",") if c]
    typer.echo(run_scale(out, uavs, humans, steps, seed, names, model, trajectory, echo=typer.echo))


if __name__ == "__main__":
    evaluate_app()
