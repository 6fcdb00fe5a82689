"""What an install sees of the package: metadata without deprecation warnings (the licence as an
SPDX expression), and the extras the Makefile's two venvs install."""

from __future__ import annotations

import subprocess
import sys
import tomllib

from service_server import ROOT

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_metadata_builds_without_warnings_and_names_the_licence(tmp_path):
    code = (
        "import sys; from setuptools import build_meta; "
        "print(build_meta.prepare_metadata_for_build_wheel(sys.argv[1]))"
    )
    r = subprocess.run([sys.executable, "-W", "always", "-c", code, str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr, r.stderr
    metadata = (tmp_path / r.stdout.strip().splitlines()[-1] / "METADATA").read_text()
    assert "License-Expression: Apache-2.0" in metadata


def test_the_server_and_the_demo_import_nothing_of_the_training_extras():
    """``make demo`` installs only ``.[service,clients]``: what it runs must not need more."""
    code = (
        "import sys, pharos.cli, service.app, service.runtime, clients.demo, clients.fleet, clients.uav, "
        "clients.mavlink.bridge, clients.mavlink.sim_vehicle; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'casadi', 'matplotlib', 'osmium', "
        "'pettingzoo', 'onnx', 'playwright', 'schemathesis'}))"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert not any(d.startswith(("torch", "casadi")) for d in extras["service"] + extras["clients"])
