"""`pharos demo` end to end: server, fleet, pedestrian feed and a MAVLink vehicle through the
bridge come up, fly without a conflict, and all stop cleanly."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from service_server import ROOT, free_port


def test_demo_runs_everything_and_stops_cleanly(tmp_path):
    port = free_port()
    out = subprocess.run(
        [sys.executable, "-m", "pharos.cli", "demo", "--port", str(port), "--uavs", "6", "--pedestrians", "6",
         "--seconds", "14"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f"dashboard http://127.0.0.1:{port}/" in out.stdout
    status = [line for line in out.stdout.splitlines() if line.startswith("tick ")]
    assert len(status) >= 5, out.stdout
    last = status[-1]
    assert re.search(r"UAVs 7 \(", last), last  # 6 simulated + the MAVLink vehicle
    assert "humans 6" in last and "conflicts 0" in last
    assert re.search(r"mav-1 (active|arrived|idle)", last), last
    logs = tmp_path / ".pharos" / "demo-logs"
    for name in ("server", "fleet", "pedestrians", "bridge", "sim-vehicle"):
        text = (logs / f"{name}.log").read_text(errors="replace")
        assert "Traceback" not in text, f"{name}:\n{text[-3000:]}"
    assert "Pharos demo: stopping" in out.stdout
