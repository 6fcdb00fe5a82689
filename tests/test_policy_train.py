"""Smoke runs of the real training entry points with tiny budgets (seconds), then export on their
output, as CleanRL tests its scripts."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner  # noqa: E402

from airspace.policy import load_policy  # noqa: E402
from policy_export.cli import train_app  # noqa: E402

TINY = ["--uavs", "3", "--humans", "2", "--envs", "8", "--quiet", "--set", "rollout_steps=10"]


def invoke(*args: str) -> str:
    result = CliRunner().invoke(train_app, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def metrics(run) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_mappo_trains_resumes_and_exports(tmp_path):
    run, model = tmp_path / "run", tmp_path / "models" / "tiny.onnx"
    # the real console entry point, in a fresh process
    subprocess.run(
        [
            sys.executable,
            "-m",
            "policy_export.cli",
            "train",
            "--algo",
            "mappo",
            "--out",
            str(run),
            "--steps",
            "160",
            *TINY,
        ],
        check=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert len(metrics(run)) == 2 and (run / "checkpoint.pt").exists()
    record = json.loads((run / "args.json").read_text())
    assert record["args"]["rollout_steps"] == 10 and record["args"]["env"]["uavs"] == 3
    assert record["args"]["gamma"] == 0.95 and record["args"]["actor_lr"] == 0.005  # Table 1

    invoke("train", "--out", str(run), "--resume", "--steps", "240", "--quiet")
    rows = metrics(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3] and rows[-1]["env_steps"] == 240
    assert all(r["executed"] == 0 for r in rows)  # the shield was on
    assert len(json.loads((run / "args.json").read_text())["commands"]) == 2

    out = invoke(
        "export",
        str(run),
        "--out",
        str(model),
        "--eval-fleets",
        "3",
        "--eval-replicas",
        "1",
        "--eval-steps",
        "5",
    )
    assert "greedy" in out and "untrained" in out
    card = json.loads(model.with_suffix(".card.json").read_text())
    assert card["algorithm"] == "mappo" and card["fleet_size"] == 3
    assert card["training"]["env_steps"] == 240 and "--resume" in card["training"]["commands"][1]
    results = card["evaluation"]["results"]
    assert set(results) == {"policy", "untrained", "random", "greedy", "hover"}
    assert "beats_greedy_hf_3" in card["evaluation"]["bars"]
    assert all(r["3"]["executed_conflicts"] == 0 for r in results.values())

    policy = load_policy(model)
    obs = np.zeros((5, 4, card["observation"]["size"]), np.float32)
    mask = np.ones((5, 4, 7), bool)
    assert np.allclose(policy(obs, mask).sum(-1), 1, atol=1e-5)


@pytest.mark.parametrize("algo", ["happo", "hatrpo"])
def test_heterogeneous_agent_algorithms_train_and_export(tmp_path, algo):
    run, model = tmp_path / "run", tmp_path / f"{algo}.onnx"
    invoke("train", "--algo", algo, "--out", str(run), "--steps", "160", *TINY)
    rows = metrics(run)
    assert len(rows) == 2 and all(np.isfinite(r["value_loss"]) for r in rows)
    invoke("export", str(run), "--out", str(model), "--no-evaluate")
    policy = load_policy(model)
    assert policy.card["algorithm"] == algo
    mask = np.ones((6, 7), bool)
    mask[:, 2] = False
    probs = policy(np.random.default_rng(0).normal(size=(6, 37)).astype(np.float32), mask)
    assert np.all(probs[:, 2] == 0) and np.allclose(probs.sum(-1), 1, atol=1e-5)


def test_bench_train_prints_its_number():
    out = invoke("bench", "train", "--envs", "8", "--uavs", "3", "--iterations", "1")
    assert "agent-steps/s" in out


def test_experiments_write_their_plots_and_csv(tmp_path):
    from policy_export.experiments import compare_algorithms, fleet_sizes

    figures, runs = tmp_path / "figures", tmp_path / "runs"
    compare_algorithms(
        figures, runs, steps=80, uavs=3, envs=4, seed=0, algos=("mappo", "happo"), settings=("UAVs only",)
    )
    fleet_sizes(figures, runs, steps=80, fleets=[3], envs=4, seed=0)
    for name in ("training_algorithms", "training_fleet"):
        assert (figures / f"{name}.png").stat().st_size > 1000
        lines = (figures / f"{name}.csv").read_text().splitlines()
        assert lines[0].startswith("experiment,setting,algo,uavs") and len(lines) > 1
    # a finished run is reused, not retrained
    stamp = (runs / "fleet-3" / "metrics.jsonl").stat().st_mtime
    fleet_sizes(figures, runs, steps=80, fleets=[3], envs=4, seed=0)
    assert (runs / "fleet-3" / "metrics.jsonl").stat().st_mtime == stamp


def test_the_fear_weight_reaches_the_training_env():
    from policy_export.common import EnvArgs, env_config

    assert env_config(EnvArgs()).params.beta_f == 2.5  # Table 1
    assert env_config(EnvArgs(beta_f=5.0), num_envs=2).params.beta_f == 5.0
