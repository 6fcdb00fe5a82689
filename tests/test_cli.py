"""The `pharos` entry point, run for real with tiny budgets."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from pharos.cli import app


def test_help_lists_the_benchmark():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0 and "bench" in result.output


def test_bench_core_prints_its_numbers():
    # a real run of the console script in a fresh process, with a tiny budget
    out = subprocess.run(
        [sys.executable, "-m", "pharos.cli", "bench", "core", "--envs", "8", "--steps", "5", "--ticks", "3"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    assert "agent-steps/s" in out and "observe + shield" in out and "median" in out


def test_bench_decision_times_the_shipped_policy():
    out = subprocess.run(
        [sys.executable, "-m", "pharos.cli", "bench", "decision", "--ticks", "3"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout
    assert "observe + ONNX" in out and "30" in out and "ms" in out
