"""`pharos bench train`: end-to-end training throughput (rollouts through the shield + updates)."""

from __future__ import annotations

import json
import os
import platform
import tempfile

import torch
from rich.console import Console
from rich.table import Table

from . import algorithm


def train_throughput(algo: str, envs: int, uavs: int, iterations: int, threads: int) -> dict[str, float]:
    """Train ``iterations`` + 1 iterations of the paper setting; the first is a warm-up.

    Returns agent-steps/s over the timed iterations (wall time of collection + GAE + updates) and
    the share of it spent collecting.
    """
    module = algorithm(algo)
    args = module.Args()
    args.env.envs, args.env.uavs, args.threads = envs, uavs, threads
    args.total_steps = (iterations + 1) * args.rollout_steps * envs
    args.checkpoint_every = 10**9
    with tempfile.TemporaryDirectory() as tmp:
        module.train(args, tmp, progress=False)
        with open(os.path.join(tmp, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f][1:]
    steps = len(rows) * args.rollout_steps * envs * uavs
    collect = sum(r["collect_s"] for r in rows)
    update = sum(r["update_s"] for r in rows)
    return {
        "agent_steps_per_s": steps / (collect + update),
        "collect_share": collect / (collect + update),
        "iteration_s": (collect + update) / len(rows),
        "agent_steps_per_iteration": steps / len(rows),
    }


def run_train_benchmark(algo: str, envs: int, uavs: int, iterations: int, threads: int) -> dict[str, float]:
    console = Console()
    console.print(
        f"[bold]pharos bench train[/] — {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, {threads} torch thread(s), single process"
    )
    with console.status(f"{algo}: {iterations} + 1 iterations of {envs}×{uavs} agents"):
        r = train_throughput(algo, envs, uavs, iterations, threads)
    table = Table(title="Pharos training benchmark")
    for col in ("what", "setting", "result"):
        table.add_column(col)
    table.add_row(
        f"{algo} training throughput",
        f"paper 30×30×10 m, 10 buildings, 10 humans, shield on, E×N = {envs}×{uavs}",
        f"{r['agent_steps_per_s']:,.0f} agent-steps/s end to end "
        f"({r['iteration_s']:.2f} s per iteration of {r['agent_steps_per_iteration']:,.0f}; "
        f"{100 * r['collect_share']:.0f}% collecting)",
    )
    console.print(table)
    return r
