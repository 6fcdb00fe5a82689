"""The paper's headline evaluation (SPEC.md, Table 2): every controller on the paper's scenarios,
a table in Table 2's shape (plus reward, collisions, arrivals, time per step) and the plots."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from airspace.scenario import EVAL_SEEDS, paper_scenario

from .controllers import CONTROLLERS, make_controller
from .runner import run

#: SPEC.md, the paper's Table 2: (method, metric) → value at 10, 20, 30 UAVs
PAPER_TABLE: dict[tuple[str, str], tuple[float, float, float]] = {
    ("ipopt", "hf"): (0.1720, 0.3953, 0.3131),
    ("ipopt", "spatial_entropy"): (29.5083, 54.3881, 81.9306),
    ("astar", "hf"): (1.0436, 1.9870, 2.6175),
    ("astar", "spatial_entropy"): (48.9936, 93.8634, 134.0800),
    ("pharos", "hf"): (0.4228, 0.9273, 1.4304),
    ("pharos", "spatial_entropy"): (49.7410, 95.9659, 137.1851),
}
PAPER_REWARD_10 = {"pharos": 67.92, "ipopt": 42.30}
PAPER_FLEETS = (10, 20, 30)

#: table rows: key in the aggregated metrics → label
ROWS: tuple[tuple[str, str], ...] = (
    ("hf", "h.f."),
    ("spatial_entropy", "s.e."),
    ("spatial_entropy_normalised", "s.e. (normalised)"),
    ("reward", "reward/step"),
    ("executed", "executed conflicts"),
    ("proposed", "proposed conflicts"),
    ("arrivals", "arrivals"),
    ("step_ms", "time/step ms (median)"),
    ("step_p99_ms", "time/step ms (p99)"),
)
NAMES = {
    "pharos": "Pharos",
    "astar": "A-star",
    "ipopt": "Ipopt",
    "greedy": "greedy",
    "hover": "hover",
    "pibt": "PIBT",
    "pibt-fear": "PIBT-fear",
    "pibt-high": "PIBT-high",
    "pibt-route": "PIBT-route",
    "pharos:route=0": "Pharos, policy alone",
    "route": "routes alone",
}


def summarise(runs: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Means over a fleet size's episodes (conflicts and arrivals: totals per episode)."""

    def mean(f: Callable[[dict[str, Any]], float]) -> float:
        return float(np.mean([f(m) for m in runs]))

    return {
        "hf": mean(lambda m: m["hf"]),
        "spatial_entropy": mean(lambda m: m["spatial_entropy"]),
        "spatial_entropy_normalised": mean(lambda m: m["spatial_entropy_normalised"]),
        "reward": mean(lambda m: m["reward_per_step"]["total"]),
        "executed": mean(lambda m: m["executed"]["total"]),
        "proposed": mean(lambda m: m["proposed"]["total"]),
        "arrivals": mean(lambda m: m["arrivals"]),
        "step_ms": mean(lambda m: m["step_ms"]["median"]),
        "step_p99_ms": mean(lambda m: m["step_ms"]["p99"]),
        "episodes": len(runs),
    }


def _paper_value(method: str, key: str, n: int) -> float | None:
    if n not in PAPER_FLEETS:
        return None
    if key == "reward" and n == 10:
        return PAPER_REWARD_10.get(method)
    row = PAPER_TABLE.get((method, key))
    return None if row is None else row[PAPER_FLEETS.index(n)]


def table_rows(summary: dict[str, dict[int, dict[str, float]]]) -> list[dict[str, Any]]:
    """Long form: one row per (method, metric, fleet size) with the paper's value where it has one."""
    rows = []
    for method, by_n in summary.items():
        for key, label in ROWS:
            for n, s in by_n.items():
                rows.append(
                    {
                        "method": NAMES.get(method, method),
                        "metric": label,
                        "uavs": n,
                        "value": s[key],
                        "paper": _paper_value(method, key, n),
                    }
                )
    return rows


def markdown_table(summary: dict[str, dict[int, dict[str, float]]]) -> str:
    """Table 2's shape: method | metric | one column per fleet size; "ours (paper …)" where the
    paper reports a value."""
    fleets = sorted({n for by_n in summary.values() for n in by_n})
    lines = [
        "| method | metric | " + " | ".join(str(n) for n in fleets) + " |",
        "|---|---|" + "---|" * len(fleets),
    ]
    for method, by_n in summary.items():
        for key, label in ROWS:
            cells = []
            for n in fleets:
                value = by_n[n][key]
                text = f"{value:.4f}" if key in ("hf", "spatial_entropy") else f"{value:.2f}"
                paper = _paper_value(method, key, n)
                cells.append(text if paper is None else f"{text} ({paper:g})")
            lines.append(f"| {NAMES.get(method, method)} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(out: Path, summary: dict, series: dict[str, dict[int, np.ndarray]]) -> None:
    """reward.png: team reward over the steps (mean over seeds), one panel per fleet size (the
    paper's Fig. 5 compares Pharos with Ipopt); fear_entropy.png: h.f. and s.e. bars;
    hf_arrivals.png: h.f. against arrivals per controller and fleet size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fleets = sorted({n for by_n in series.values() for n in by_n})
    fig, axes = plt.subplots(1, len(fleets), figsize=(5 * len(fleets), 3.6), squeeze=False)
    for ax, n in zip(axes[0], fleets, strict=True):
        for method, by_n in series.items():
            ax.plot(by_n[n], label=NAMES.get(method, method), lw=1.8 if method == "pharos" else 1.0)
        ax.set_title(f"{n} UAVs")
        ax.set_xlabel("step")
        ax.set_ylabel("team reward")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(out / "reward.png", dpi=120)
    plt.close(fig)

    methods = list(summary)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    width = 0.8 / len(methods)
    x = np.arange(len(fleets))
    for ax, key, label in ((axes[0], "hf", "h.f. (paper units)"), (axes[1], "spatial_entropy", "s.e.")):
        for i, method in enumerate(methods):
            ax.bar(
                x + i * width,
                [summary[method][n][key] for n in fleets],
                width,
                label=NAMES.get(method, method),
            )
        ax.set_xticks(x + width * (len(methods) - 1) / 2, [f"{n} UAVs" for n in fleets])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "fear_entropy.png", dpi=120)
    plt.close(fig)

    # the trade-off at a glance: one panel per fleet size, one point per controller; down and to
    # the right is better (hover, which never arrives, would only stretch the axis)
    fig, axes = plt.subplots(1, len(fleets), figsize=(5.2 * len(fleets), 4.4), squeeze=False)
    markers = "osD^v<>phX*P"
    for ax, n in zip(axes[0], fleets, strict=True):
        for i, method in enumerate(methods):
            s = summary[method][n]
            if method == "hover":
                continue
            ax.scatter(
                s["arrivals"],
                s["hf"],
                marker=markers[i % len(markers)],
                s=60 if method == "pharos" else 36,
                color=f"C{i % 10}",
                label=NAMES.get(method, method),
                zorder=3,
            )
        ax.set_title(f"{n} UAVs")
        ax.set_xlabel("arrivals per episode")
        ax.set_ylabel("h.f. (paper units)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=8)
    fig.tight_layout(rect=(0, 0.06 * ((len(labels) + 5) // 6), 1, 1))
    fig.savefig(out / "hf_arrivals.png", dpi=120)
    plt.close(fig)


def run_paper(
    out: str | os.PathLike[str],
    fleets: Sequence[int] = PAPER_FLEETS,
    seeds: int = 5,
    controllers: Sequence[str] | None = None,
    model: str | os.PathLike[str] | None = None,
    steps: int = 200,
    echo: Callable[[str], None] = print,
    scenario_seeds: Sequence[int] | None = None,
    jobs: int = 1,
) -> str:
    """Every controller × fleet size × held-out scenario seed → out/{table.md, table.csv,
    runs.json, reward.png, fear_entropy.png, hf_arrivals.png}; returns the Markdown table.
    ``scenario_seeds`` replaces the held-out seeds (development runs: compare candidates there,
    not on the held-out seeds). ``jobs`` > 1 runs the (controller, fleet size) cases in that many
    processes: the same numbers, except the times per step, which then share the cores."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(controllers or CONTROLLERS)
    for name in names:  # a bad name or option fails here, before any episode runs
        make_controller(name, model)
    seed_list = list(EVAL_SEEDS[:seeds] if scenario_seeds is None else scenario_seeds)
    cases = [(name, n) for name in names for n in fleets]
    args = [(name, model, n, seed_list, steps) for name, n in cases]
    if jobs > 1:  # each case in a process of its own; the results are the same, the times slower
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            done = list(pool.map(_case, *zip(*args, strict=True)))
    else:
        done = [_case(*a) for a in args]
    runs: list[dict[str, Any]] = []
    summary: dict[str, dict[int, dict[str, float]]] = {name: {} for name in names}
    series: dict[str, dict[int, np.ndarray]] = {name: {} for name in names}
    for (name, n), (metrics, reward) in zip(cases, done, strict=True):
        runs.extend(metrics)
        summary[name][n] = summarise(metrics)
        series[name][n] = reward
        s = summary[name][n]
        echo(
            f"{name:7s} {n:3d} UAVs: h.f. {s['hf']:.4f} s.e. {s['spatial_entropy']:.2f} "
            f"reward {s['reward']:.2f} executed {s['executed']:.1f} {s['step_ms']:.2f} ms/step"
        )
    table = markdown_table(summary)
    (out / "table.md").write_text(table + "\n", encoding="utf-8")
    with (out / "table.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, ["method", "metric", "uavs", "value", "paper"])
        writer.writeheader()
        writer.writerows(table_rows(summary))
    (out / "runs.json").write_text(json.dumps(runs, indent=1) + "\n", encoding="utf-8")
    plot(out, summary, series)
    return table


def _case(name: str, model, n: int, seeds: list[int], steps: int) -> tuple[list[dict[str, Any]], np.ndarray]:
    """One controller at one fleet size over the scenario seeds: each episode's metrics and the
    mean reward per step."""
    spec = make_controller(name, model)
    results = [
        run(paper_scenario(n, seed), spec, steps, scenario_name=f"paper_scenario({n}, {seed})")
        for seed in seeds
    ]
    return [r.metrics for r in results], np.mean([r.reward for r in results], axis=0)


def run_scale(
    out: str | os.PathLike[str],
    uavs: int = 1000,
    humans: int = 1000,
    steps: int = 200,
    seed: int = 7,
    controllers: Sequence[str] = ("pharos", "greedy"),
    model: str | os.PathLike[str] | None = None,
    trajectory: bool = False,
    echo: Callable[[str], None] = print,
) -> str:
    """A generated 300 m street-grid city (``city_world``) with ``uavs`` UAVs and ``humans``
    pedestrians → out/scenario.json, out/CONTROLLER/metrics.json (and trajectory.jsonl when
    asked: about 40 MB per 200 steps of 1,000 UAVs), out/scale.md; returns the Markdown table."""
    from airspace.generate import city_world
    from airspace.scenario import generate_scenario, save_scenario

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = generate_scenario(city_world(seed), uavs, humans, seed=seed, steps=steps)
    save_scenario(scenario, out / "scenario.json")
    results = {}
    for name in controllers:
        target = out / name
        r = run(
            scenario,
            make_controller(name, model),
            steps,
            out=target if trajectory else None,
            scenario_name="scenario.json",
        )
        target.mkdir(parents=True, exist_ok=True)
        (target / "metrics.json").write_text(json.dumps(r.metrics, indent=2) + "\n", encoding="utf-8")
        results[name] = r.metrics
        echo(f"{name}: {r.metrics['step_ms']['median']:.2f} ms/step, executed {r.metrics['executed']}")
    rows = [
        ("h.f.", lambda m: f"{m['hf']:.4f}"),
        ("s.e.", lambda m: f"{m['spatial_entropy']:.2f}"),
        ("s.e. (normalised)", lambda m: f"{m['spatial_entropy_normalised']:.3f}"),
        ("reward/step", lambda m: f"{m['reward_per_step']['total']:.2f}"),
        (
            "executed conflicts (overlap/building/out/human)",
            lambda m: "/".join(
                str(m["executed"][k]) for k in ("uav_overlap", "building", "out_of_world", "human")
            ),
        ),
        ("proposed conflicts", lambda m: str(m["proposed"]["total"])),
        ("arrivals", lambda m: str(m["arrivals"])),
        ("progress (m)", lambda m: f"{m['progress_m']:.1f}"),
        (
            "controller ms/step (median / p99)",
            lambda m: f"{m['control_ms']['median']:.2f} / {m['control_ms']['p99']:.2f}",
        ),
        (
            "step ms incl. env (median / p99)",
            lambda m: f"{m['step_ms']['median']:.2f} / {m['step_ms']['p99']:.2f}",
        ),
    ]
    lines = [
        f"{len(scenario.buildings)} buildings, {uavs} UAVs, {humans} humans, {steps} steps, seed {seed}",
        "",
        "| metric | " + " | ".join(NAMES.get(n, n) for n in results) + " |",
        "|---|" + "---|" * len(results),
    ]
    lines += [f"| {label} | " + " | ".join(f(m) for m in results.values()) + " |" for label, f in rows]
    table = "\n".join(lines)
    (out / "scale.md").write_text(table + "\n", encoding="utf-8")
    return table
