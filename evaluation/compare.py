"""``pharos evaluate compare``: do two models differ, and by at most how much? Both on the same
held-out scenarios of the paper's setting (the policies alone through the shield, without the
service's fear-aware routes: the models are what differs), many more of them than Table 2's five,
and per metric the paired difference with its confidence intervals.

The five scenarios of Table 2 give means whose run-to-run spread (a few arrivals, a few tenths of
spatial entropy) is as large as the differences between two trained models, so "no worse than
the table" is decided here, on ``--scenarios`` worlds per fleet size and paired by scenario.

The verdicts are taken at a familywise 95% per compared model: with 18 comparisons (6 metrics ×
3 fleet sizes) of two models that do not differ at all, about one 95% interval would exclude 0 by
chance, so each verdict reads the Bonferroni-widened interval (Student's t, 1 − 0.05/36 two-sided:
3.07 standard errors at 100 scenarios instead of 1.98); the table shows both. "not significant"
means that interval contains 0, not that the models are equal: its far end bounds how much worse
the other model can be. (Executed conflicts are 0 under the shield; counting them makes the
correction a little conservative.)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from airspace.scenario import EVAL_SEEDS, paper_scenario

from .controllers import make_controller
from .runner import run

#: (key in a run's metrics, label, higher is better)
METRICS: tuple[tuple[str, str, bool], ...] = (
    ("hf", "h.f.", False),
    ("spatial_entropy", "s.e.", True),
    ("arrivals", "arrivals", True),
    ("reward", "reward/step", True),
    ("proposed", "proposed conflicts", False),
    ("executed", "executed conflicts", False),
)


def episode_values(metrics: dict[str, Any]) -> dict[str, float]:
    """One run's metrics → the compared numbers (as ``evaluation.paper.summarise`` reads them)."""
    return {
        "hf": metrics["hf"],
        "spatial_entropy": metrics["spatial_entropy"],
        "arrivals": metrics["arrivals"],
        "reward": metrics["reward_per_step"]["total"],
        "proposed": metrics["proposed"]["total"],
        "executed": metrics["executed"]["total"],
    }


def held_out_seeds(count: int) -> list[int]:
    """Table 2's five held-out seeds, then the ones after them (training draws 63-bit seeds of its
    own generator, so none of these is a training world)."""
    return [EVAL_SEEDS[0] + k for k in range(count)]


def mean_ci(x: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Mean and the half-width of its two-sided ``level`` confidence interval (Student's t with
    n − 1 degrees of freedom)."""
    from scipy.stats import t

    n = len(x)
    if n < 2:
        raise ValueError("a confidence interval needs at least two scenarios")
    q = float(t.ppf(1 - (1 - level) / 2, n - 1))
    return float(np.mean(x)), q * float(np.std(x, ddof=1)) / math.sqrt(n)


def compare(
    models: Sequence[str | os.PathLike[str]],
    fleets: Sequence[int] = (10, 20, 30),
    scenarios: int = 40,
    steps: int = 200,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Every model × fleet size × scenario → ``{"models", "seeds", "values": {model: {n: {metric:
    [per scenario]}}}}``; the first model is the one the others are compared with."""
    seeds = held_out_seeds(scenarios)
    values: dict[str, dict[str, dict[str, list[float]]]] = {}
    for model in models:
        spec = make_controller("pharos:route=0", model)  # the policies themselves, not under the routes
        values[str(model)] = {}
        for n in fleets:
            rows = [episode_values(run(paper_scenario(n, seed), spec, steps).metrics) for seed in seeds]
            values[str(model)][str(n)] = {k: [r[k] for r in rows] for k, _, _ in METRICS}
            v = values[str(model)][str(n)]
            echo(
                f"{Path(model).name} {n:3d} UAVs × {len(seeds)} scenarios: h.f. {np.mean(v['hf']):.4f} "
                f"s.e. {np.mean(v['spatial_entropy']):.2f} arrivals {np.mean(v['arrivals']):.1f}"
            )
    return {"models": [str(m) for m in models], "fleets": list(fleets), "seeds": seeds, "steps": steps,
            "values": values}  # fmt: skip


def verdicts(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Per other model, fleet size and metric: both means, the paired difference (other − first)
    with its 95% CI, and whether the other is *worse*: the whole familywise interval (``ci_fw``,
    Bonferroni over this model's comparisons) on the worse side."""
    base, *others = result["models"]
    familywise = 1 - 0.05 / (len(result["fleets"]) * len(METRICS))
    out = []
    for other in others:
        for n in map(str, result["fleets"]):
            for key, label, higher_better in METRICS:
                a = np.array(result["values"][base][n][key])
                b = np.array(result["values"][other][n][key])
                d, ci = mean_ci(b - a)
                _, hw = mean_ci(b - a, familywise)
                worse = (d + hw < 0) if higher_better else (d - hw > 0)
                better = (d - hw > 0) if higher_better else (d + hw < 0)
                verdict = "worse" if worse else "better" if better else "not significant"
                out.append({"model": other, "uavs": int(n), "metric": label, "base": float(a.mean()),
                            "other": float(b.mean()), "diff": d, "ci": ci, "ci_fw": hw,
                            "verdict": verdict})  # fmt: skip
    return out


def markdown(result: dict[str, Any]) -> str:
    base = Path(result["models"][0]).name
    lines = [
        f"Paired by scenario: {len(result['seeds'])} held-out scenarios per fleet size "
        f"(`paper_scenario(n, seed)`, seeds {result['seeds'][0]}–{result['seeds'][-1]}), "
        f"{result['steps']} steps, shield on; difference = other − {base}, ± its 95% CI and ± the "
        f"familywise 95% interval (Bonferroni over the {len(result['fleets']) * len(METRICS)} comparisons "
        "of a model) that the verdict reads.",
        "",
        f"| model | UAVs | metric | {base} | that model | difference ± 95% | ± familywise | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in verdicts(result):
        lines.append(
            f"| {Path(v['model']).name} | {v['uavs']} | {v['metric']} | {v['base']:.4g} | {v['other']:.4g} "
            f"| {v['diff']:+.4g} ± {v['ci']:.3g} | ± {v['ci_fw']:.3g} | {v['verdict']} |"
        )
    return "\n".join(lines)


def run_compare(out: str | os.PathLike[str], models: Sequence[str], fleets: Sequence[int], scenarios: int,
                steps: int, echo: Callable[[str], None] = print) -> str:  # fmt: skip
    """``compare`` → out/{compare.json, compare.md}; returns the Markdown."""
    if len(models) < 2:
        raise ValueError("compare needs at least two models")
    if scenarios < 2:
        raise ValueError("compare needs at least two scenarios (a confidence interval)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = compare(models, fleets, scenarios, steps, echo)
    (out / "compare.json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    table = markdown(result)
    (out / "compare.md").write_text(table + "\n", encoding="utf-8")
    return table
