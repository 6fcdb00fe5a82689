"""Typer commands of the training side: ``train``, ``export``, ``bench train`` and the paper's
training ``experiments``. torch is imported inside the commands, never at import time.

Hooked into the ``pharos`` console script by ``register(app, bench)``; also runnable alone as
``python -m policy_export.cli {train,export,bench,experiments} ...``.
"""

from __future__ import annotations

import json
import os
from dataclasses import fields, is_dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the env is single-threaded numpy; see Args.threads

import typer  # noqa: E402

from . import algorithm  # noqa: E402


class Algo(StrEnum):
    mappo = "mappo"
    happo = "happo"
    hatrpo = "hatrpo"


def _convert(text: str, current: Any) -> Any:
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise typer.BadParameter(f"expected a boolean, got {text!r}")
    if isinstance(current, int):
        return int(float(text))
    if isinstance(current, float):
        return float(text)
    return text


def apply_overrides(args: Any, pairs: list[str]) -> None:
    """``--set key=value`` (``env.key=value`` for the setting) onto the Args dataclass, in place."""
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise typer.BadParameter(f"--set expects key=value, got {pair!r}")
        target, name = args, key
        if "." in key:
            head, name = key.split(".", 1)
            target = getattr(args, head, None)
        names = {f.name for f in fields(target)} if is_dataclass(target) else set()
        if name not in names or is_dataclass(getattr(target, name)):
            known = sorted(f.name for f in fields(args)) + [f"env.{f.name}" for f in fields(args.env)]
            raise typer.BadParameter(f"unknown setting {key!r}; known: {', '.join(known)}")
        setattr(target, name, _convert(value, getattr(target, name)))


def args_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) Args dataclass from its JSON form."""
    kwargs = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        default = f.default_factory() if callable(f.default_factory) else None  # type: ignore[misc]
        kwargs[f.name] = args_from_dict(type(default), value) if is_dataclass(default) else value
    return cls(**kwargs)


def train(
    out: Annotated[Path, typer.Option("--out", help="RUNDIR: args.json, metrics.jsonl, checkpoint.pt, …")],
    algo: Annotated[Algo, typer.Option(help="training algorithm")] = Algo.mappo,
    uavs: Annotated[int, typer.Option(help="N: UAVs per environment (also K of the id feature)")] = 10,
    humans: Annotated[int, typer.Option(help="H: pedestrians per environment (0: none)")] = 10,
    buildings: Annotated[bool, typer.Option(help="generate the paper's 10 buildings per world")] = True,
    steps: Annotated[
        int | None, typer.Option(help="env steps summed over envs [default: the algorithm's]")
    ] = None,
    envs: Annotated[int, typer.Option(help="E: environments stepped together in-process")] = 256,
    seed: Annotated[int, typer.Option()] = 1,
    spec: Annotated[str, typer.Option(help="observation spec")] = "pharos-v1",
    resume: Annotated[
        bool, typer.Option(help="continue RUNDIR's run with its settings (--steps extends)")
    ] = False,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="any Args field: key=value, env.key=value")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Train a policy on the vectorised environment, with the shield on (see policy_export.common)."""
    # the command as a complete, canonical line (recorded in args.json and the model card)
    if resume:
        command = f"pharos train --out {out} --resume" + (f" --steps {steps}" if steps is not None else "")
    else:
        command = (
            f"pharos train --algo {algo.value} --uavs {uavs} --humans {humans} "
            f"--{'' if buildings else 'no-'}buildings"
            + (f" --steps {steps}" if steps is not None else "")
            + f" --envs {envs} --seed {seed} --spec {spec} --out {out}"
        )
    command += "".join(f" --set {pair}" for pair in set_ or [])
    if resume:
        record = json.loads((out / "args.json").read_text())
        module = algorithm(record["algo"])
        args = args_from_dict(module.Args, record["args"])
    else:
        module = algorithm(algo.value)
        args = module.Args()
        args.env.uavs, args.env.humans, args.env.buildings = uavs, humans, buildings
        args.env.envs, args.env.spec, args.seed = envs, spec, seed
    if steps is not None:
        args.total_steps = steps
    apply_overrides(args, set_ or [])
    try:
        summary = module.train(args, out, resume=resume, command=command, progress=not quiet)
    except (FileExistsError, FileNotFoundError) as e:
        raise typer.BadParameter(str(e), param_hint="--out") from None
    typer.echo(
        f"{summary['algo']}: {summary['env_steps']:,} env steps ({summary['agent_steps']:,} agent-steps) "
        f"in {summary['wall_time_s']:.0f} s → {out}"
    )


def export(
    rundir: Annotated[Path, typer.Argument(help="a training run directory")],
    out: Annotated[Path, typer.Option("--out", help="models/NAME.onnx (card: models/NAME.card.json)")],
    evaluate: Annotated[
        bool, typer.Option(help="evaluate with the shield on; metrics go in the card")
    ] = True,
    eval_fleets: Annotated[str, typer.Option(help="fleet sizes to evaluate at")] = "10,20,30",
    eval_replicas: Annotated[int, typer.Option(help="envs per held-out scenario")] = 4,
    eval_steps: Annotated[int, typer.Option(help="steps per evaluation episode")] = 200,
) -> None:
    """Export a run's actor as ONNX with its model card (and evaluation against the baselines)."""
    from .export import export_run

    card = export_run(
        rundir,
        out,
        evaluate=evaluate,
        fleet_sizes=tuple(int(n) for n in eval_fleets.split(",")),
        replicas=eval_replicas,
        steps=eval_steps,
    )
    typer.echo(f"wrote {out} and {card['card_file']}")
    if evaluate:
        from .export import evaluation_table

        typer.echo(evaluation_table(card))


def bench_train(
    envs: Annotated[int, typer.Option(help="E: environments stepped together")] = 256,
    uavs: Annotated[int, typer.Option(help="N: UAVs per environment")] = 10,
    iterations: Annotated[int, typer.Option(help="training iterations to time (after one warm-up)")] = 8,
    algo: Annotated[Algo, typer.Option()] = Algo.mappo,
    threads: Annotated[int, typer.Option(help="torch threads")] = 1,
) -> None:
    """Training throughput, end to end (collection through the shield + updates), in agent-steps/s."""
    from .bench import run_train_benchmark

    run_train_benchmark(algo.value, envs=envs, uavs=uavs, iterations=iterations, threads=threads)


experiments_app = typer.Typer(help="The paper's training experiments (PNG + CSV).", no_args_is_help=True)


@experiments_app.command("algorithms")
def experiments_algorithms(
    out: Annotated[Path, typer.Option(help="where training_algorithms.{png,csv} go")] = Path("docs/figures"),
    runs: Annotated[Path, typer.Option(help="run directories")] = Path("runs/experiments"),
    steps: Annotated[int, typer.Option(help="env steps per run")] = 300_000,
    uavs: Annotated[int, typer.Option(help="UAVs per environment")] = 4,
    envs: Annotated[int, typer.Option()] = 128,
    seed: Annotated[int, typer.Option()] = 1,
) -> None:
    """MAPPO vs HAPPO vs HATRPO reward curves: UAVs only; + humans; + humans + buildings."""
    from .experiments import compare_algorithms

    compare_algorithms(out, runs, steps=steps, uavs=uavs, envs=envs, seed=seed)


@experiments_app.command("fleet")
def experiments_fleet(
    out: Annotated[Path, typer.Option(help="where training_fleet.{png,csv} go")] = Path("docs/figures"),
    runs: Annotated[Path, typer.Option(help="run directories")] = Path("runs/experiments"),
    steps: Annotated[int, typer.Option(help="env steps per run")] = 300_000,
    fleets: Annotated[str, typer.Option(help="fleet sizes")] = "4,6,8,10,15,20",
    envs: Annotated[int, typer.Option()] = 128,
    seed: Annotated[int, typer.Option()] = 1,
) -> None:
    """MAPPO convergence at several fleet sizes (paper setting: humans and buildings)."""
    from .experiments import fleet_sizes

    fleet_sizes(out, runs, steps=steps, fleets=[int(n) for n in fleets.split(",")], envs=envs, seed=seed)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``train``, ``export``, ``experiments`` to the pharos app and ``train`` to its bench group."""
    app.command("train")(train)
    app.command("export")(export)
    app.add_typer(experiments_app, name="experiments")
    bench.command("train")(bench_train)


train_app = typer.Typer(
    help="Pharos training (torch): train, export, bench, experiments.", no_args_is_help=True
)
_bench = typer.Typer(help="Benchmarks that print numbers.", no_args_is_help=True)
train_app.add_typer(_bench, name="bench")
register(train_app, _bench)

if __name__ == "__main__":
    train_app()
