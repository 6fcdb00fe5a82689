"""The layers of DESIGN.md, checked in a fresh interpreter: the core and the service import no CLI
or terminal framework (typer, rich) and no torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

FORBIDDEN = ("typer", "rich", "torch")


@pytest.mark.parametrize("module", ["airspace.osm", "airspace.policy", "service.app"])
def test_importing_leaves_out_the_cli_and_torch(module):
    code = (
        f"import sys, {module}; "
        f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & {set(FORBIDDEN)!r})))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [], f"importing {module} imported {done.stdout.strip()}"
