"""The Makefile as a newcomer meets it: Chromium for the browser tests is installed with the
least change, saying first what it will do, and not at all when it is there; the demo's venv
installs only what the demo imports. (apt-get is a stand-in here that records its calls.)"""

from __future__ import annotations

import subprocess

import pytest
from service_server import ROOT

SIMULATION = {
    "fresh": "Inst libfoo1 (1.0 Debian:13/stable [amd64])\nInst chromium (140.0 Debian:13/stable [amd64])\n",
    "upgrades": "Inst libudev1 [257.1-1] (257.8-1 Debian:13/stable [amd64])\n"
    "Inst chromium (140.0 Debian:13/stable [amd64])\n",
}


def fake_apt(tmp_path, simulation: str):
    calls = tmp_path / "calls"
    apt = tmp_path / "apt-get"
    (tmp_path / "plan").write_text(simulation)
    apt.write_text(
        f'#!/bin/sh\necho "$*" >> {calls}\n'
        f'case "$*" in *" -s "*) cat {tmp_path / "plan"};; *" -y "*) touch {tmp_path / "chromium"};; esac\n'
    )
    apt.chmod(0o755)
    return apt, calls


def make(tmp_path, apt, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["make", "--no-print-directory", f"APT={apt}", f"CHROMIUM={tmp_path / 'chromium'}", *extra,
         str(tmp_path / "chromium")],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_chromium_installs_without_recommends_and_says_so_first(tmp_path):
    apt, calls = fake_apt(tmp_path, SIMULATION["fresh"])
    r = make(tmp_path, apt)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "installing Debian's 'chromium'" in r.stdout and "  install libfoo1" in r.stdout
    assert calls.read_text().splitlines()[-1] == "install -y -q --no-install-recommends chromium"
    # once it is there, nothing happens
    again = make(tmp_path, apt)
    assert again.returncode == 0 and "apt" not in again.stdout and len(calls.read_text().splitlines()) == 3


@pytest.mark.parametrize("allow", [False, True])
def test_chromium_never_upgrades_installed_packages_unless_allowed(tmp_path, allow):
    apt, calls = fake_apt(tmp_path, SIMULATION["upgrades"])
    r = make(tmp_path, apt, *(["CHROMIUM_UPGRADES=yes"] if allow else []))
    assert "upgrade libudev1 (installed: 257.1-1)" in r.stdout
    installed = any(" -y " in line for line in calls.read_text().splitlines())
    assert (r.returncode == 0) == allow == installed, r.stdout + r.stderr
    if not allow:
        assert "CHROMIUM_UPGRADES=yes" in r.stdout


def test_the_demo_venv_has_only_what_the_demo_imports():
    r = subprocess.run(["make", "-n", "--no-print-directory", "-B", "VENV=/nonexistent/venv", "demo"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert "-e '.[service,clients]'" in r.stdout and "[dev]" not in r.stdout, r.stdout
