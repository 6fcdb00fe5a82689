"""The paper's training experiments as plots (PNG) with the CSV behind them: MAPPO vs HAPPO vs
HATRPO in three settings, and MAPPO at several fleet sizes. Each run keeps its own run directory, so
an interrupted experiment resumes where it stopped and a finished run is reused."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rich.console import Console

from . import ALGORITHMS, algorithm

#: The three settings of the paper's MARL comparison: (humans, buildings).
SETTINGS: dict[str, tuple[int, bool]] = {
    "UAVs only": (0, False),
    "UAVs + humans": (10, False),
    "UAVs + humans + buildings": (10, True),
}
COLUMNS = [
    "experiment",
    "setting",
    "algo",
    "uavs",
    "iteration",
    "env_steps",
    "agent_steps",
    "wall_time_s",
    "reward",
    "reward_per_uav",
    "fear",
    "arrivals",
    "proposed",
    "interventions",
]


def train_or_reuse(
    algo: str,
    run: Path,
    uavs: int,
    humans: int,
    buildings: bool,
    steps: int,
    envs: int,
    seed: int,
    command: str,
) -> list[dict]:
    """Train ``run`` to ``steps`` env steps (resuming a partial run, reusing a finished one) → its metrics."""
    module = algorithm(algo)
    args = module.Args()
    args.env.uavs, args.env.humans, args.env.buildings, args.env.envs = uavs, humans, buildings, envs
    args.total_steps, args.seed = steps, seed
    summary = run / "summary.json"
    if not (summary.exists() and json.loads(summary.read_text())["env_steps"] >= steps):
        module.train(args, run, resume=(run / "checkpoint.pt").exists(), command=command, progress=False)
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _rows(experiment: str, setting: str, algo: str, uavs: int, metrics: list[dict]) -> list[dict]:
    return [
        {
            "experiment": experiment,
            "setting": setting,
            "algo": algo,
            "uavs": uavs,
            **{k: m[k] for k in COLUMNS[4:] if k in m},
            "reward_per_uav": m["reward"] / uavs,
        }
        for m in metrics
    ]


def _write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if len(y) < window:
        return y
    kernel = np.ones(window) / window
    head = np.cumsum(y[: window - 1]) / np.arange(1, window)
    return np.concatenate([head, np.convolve(y, kernel, mode="valid")])


def compare_algorithms(
    out: Path,
    runs: Path,
    steps: int,
    uavs: int,
    envs: int,
    seed: int,
    algos: Sequence[str] = ALGORITHMS,
    settings: Sequence[str] = tuple(SETTINGS),
) -> Path:
    """MAPPO vs HAPPO vs HATRPO reward curves per setting → ``out/training_algorithms.{png,csv}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    console = Console()
    command = f"pharos experiments algorithms --steps {steps} --uavs {uavs} --envs {envs} --seed {seed}"
    rows: list[dict] = []
    fig, axes = plt.subplots(1, len(settings), figsize=(5 * len(settings), 4), squeeze=False, sharey=False)
    for ax, setting in zip(axes[0], settings, strict=True):
        humans, buildings = SETTINGS[setting]
        for algo in algos:
            name = f"{setting.replace(' + ', '+').replace(' ', '-').lower()}-{algo}"
            console.print(f"[bold]{setting}[/]: {algo} ({steps:,} env steps, {uavs} UAVs)")
            metrics = train_or_reuse(algo, runs / name, uavs, humans, buildings, steps, envs, seed, command)
            rows += _rows("algorithms", setting, algo, uavs, metrics)
            x = np.array([m["env_steps"] for m in metrics])
            ax.plot(x, _smooth(np.array([m["reward"] for m in metrics]), 5), label=algo.upper())
        ax.set_title(f"{setting} ({uavs} UAVs)")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("mean team reward per step")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"MAPPO vs HAPPO vs HATRPO, shield on, {steps:,} env steps per run")
    fig.text(0.5, 0.005, command, ha="center", fontsize=8, color="gray")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out.mkdir(parents=True, exist_ok=True)
    png = out / "training_algorithms.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    _write_csv(out / "training_algorithms.csv", rows)
    return png


def fleet_sizes(out: Path, runs: Path, steps: int, fleets: Sequence[int], envs: int, seed: int) -> Path:
    """MAPPO convergence per fleet size in the paper setting → ``out/training_fleet.{png,csv}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    console = Console()
    command = (
        f"pharos experiments fleet --steps {steps} --fleets {','.join(map(str, fleets))} "
        f"--envs {envs} --seed {seed}"
    )
    rows: list[dict] = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for n in fleets:
        console.print(f"[bold]MAPPO[/], {n} UAVs ({steps:,} env steps)")
        metrics = train_or_reuse("mappo", runs / f"fleet-{n}", n, 10, True, steps, envs, seed, command)
        rows += _rows("fleet", "UAVs + humans + buildings", "mappo", n, metrics)
        x = np.array([m["env_steps"] for m in metrics])
        reward = np.array([m["reward"] for m in metrics])
        axes[0].plot(x, _smooth(reward, 5), label=f"{n} UAVs")
        axes[1].plot(x, _smooth(reward / n, 5), label=f"{n} UAVs")
    for ax, label in zip(axes, ["mean team reward per step", "team reward per step and UAV"], strict=True):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"MAPPO convergence by fleet size (paper setting, shield on, {steps:,} env steps per run)")
    fig.text(0.5, 0.005, command, ha="center", fontsize=8, color="gray")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out.mkdir(parents=True, exist_ok=True)
    png = out / "training_fleet.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    _write_csv(out / "training_fleet.csv", rows)
    return png
