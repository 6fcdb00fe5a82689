"""``pharos bench start``: how long ``pharos serve`` (its defaults: the shipped map and model, the
in-process store) takes from its exec until ``/readyz`` says ready, and from a ``kill -9`` of its
worker until the next worker is ready; and where a cold start's time goes.

Each run execs ``pharos serve`` on a free loopback port and asks ``/readyz`` on a connection made
at once: it waits in the listening socket's backlog, so the answer comes as soon as a worker
serves. The steps, and the CPU seconds spent on the way (which a busy machine inflates less than
the times), come from the line the worker logs when it serves (``service/startup.py``); the
imports from one more start under ``python -X importtime``."""

from __future__ import annotations

import http.client
import os
import re
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from service.supervisor import RAN_S

from .processes import ROOT, free_port

#: the worker's line once it serves: "…; ready 0.62 s after `pharos serve` began, 0.71 s of CPU on
#: the way (0.30 s before the fork): fork 0.12 s, …"
READY_LINE = re.compile(
    r"; ready ([\d.]+) s after (.+?), ([\d.]+) s of CPU on the way(?: \(([\d.]+) s before the fork\))?: "
    r"(.*)$",
    re.M,
)
STEP = re.compile(r"([\w ]+?) ([\d.]+) s(?:, |$)")
#: import lines of ``python -X importtime``: self µs | cumulative µs | indented name
IMPORT_LINE = re.compile(r"^import time:\s+(\d+) \|\s+\d+ \|( *)(\S+)", re.M)


@dataclass
class Start:
    """One cold start and the worker kills after it; the steps and CPU seconds from the log."""

    ready_s: float
    steps: dict[str, float] = field(default_factory=dict)
    cpu_s: float | None = None
    restarts_s: list[float] = field(default_factory=list)
    restart_steps: list[dict[str, float]] = field(default_factory=list)
    restart_cpu_s: list[float] = field(default_factory=list)
    cpu_before_fork_s: float = 0.0
    began: str = "`pharos serve` began"
    """What the first worker's clock started at."""
    forked_to_ready_s: list[float] = field(default_factory=list)


def _command() -> list[str]:
    """``pharos serve`` as the console script runs it (``python -m pharos.cli`` where it is missing)."""
    script = Path(sys.executable).with_name("pharos")
    return [str(script), "serve"] if script.exists() else [sys.executable, "-m", "pharos.cli", "serve"]


def _get(port: int, path: str, timeout: float = 60.0) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def _wait_ready(port: int, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> float:
    """When (monotonic) ``/readyz`` first answered 200."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"pharos serve exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            if _get(port, "/readyz", timeout=deadline - time.monotonic())[0] == 200:
                return time.monotonic()
        except OSError:  # (refused: not listening yet)
            pass
        time.sleep(0.005)
    raise RuntimeError(f"pharos serve not ready in {timeout} s:\n{log.read_text()[-3000:]}")


def _worker_pid(port: int) -> int:
    import json

    return json.loads(_get(port, "/healthz")[1])["pid"]


def _cpu_s(pid: int) -> float | None:
    """User and system CPU seconds of ``pid`` so far (None where /proc is missing)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _settled(pid: int, quiet_s: float = 0.5, timeout: float = 60.0) -> None:
    """Wait until the supervisor has imported what later workers need: its CPU time stops growing."""
    deadline = time.monotonic() + timeout
    last, since = _cpu_s(pid), time.monotonic()
    if last is None:
        time.sleep(5.0)
        return
    while time.monotonic() < deadline:
        time.sleep(0.1)
        now = _cpu_s(pid)
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return


def _read_log(start: Start, log: str) -> None:
    """The steps and CPU seconds of each worker's ready line: the first worker's, then those
    after each kill."""
    for i, (ready, what, cpu, before, steps) in enumerate(READY_LINE.findall(log)):
        took = {name: float(s) for name, s in STEP.findall(steps)}
        if i == 0:
            start.steps, start.cpu_s, start.cpu_before_fork_s = took, float(cpu), float(before or 0)
            start.began = what
        else:
            start.restart_steps.append(took)
            start.restart_cpu_s.append(float(cpu))
            start.forked_to_ready_s.append(float(ready))


def _env() -> dict[str, str]:
    """The defaults (no PHAROS_* of this shell), and a token given: none is read or written."""
    keep = {k: v for k, v in os.environ.items() if not k.startswith("PHAROS_")}
    return {**keep, "PHAROS_ADMIN_TOKEN": secrets.token_urlsafe(24), "PHAROS_LOG_LEVEL": "info"}


def one_start(restarts: int, workdir: Path) -> Start:
    """Exec ``pharos serve``, wait until it is ready, then kill its worker ``restarts`` times."""
    port, log = free_port(), workdir / f"serve-{secrets.token_hex(3)}.log"
    with open(log, "wb") as out:
        began = time.monotonic()
        proc = subprocess.Popen([*_command(), "--port", str(port)], cwd=workdir, env=_env(),
                                stdout=out, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        ready = _wait_ready(port, proc, log)
        start, worker = Start(ready - began), _worker_pid(port)
        for _ in range(restarts):
            # (one that had served less than RAN_S would be replaced only after a back-off)
            time.sleep(max(0.0, ready + 1.5 * RAN_S - time.monotonic()))
            _settled(proc.pid)
            os.kill(worker, signal.SIGKILL)
            killed = time.monotonic()
            while (pid := _worker_pid(port)) == worker:  # (a request the dying worker took)
                time.sleep(0.005)
            ready = _wait_ready(port, proc, log)
            start.restarts_s.append(ready - killed)
            worker = pid
        time.sleep(0.2)  # (the last line is flushed)
        _read_log(start, log.read_text(errors="replace"))
        return start
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def import_times(workdir: Path) -> tuple[float, dict[str, float], int]:
    """One unsupervised start under ``python -X importtime``: (seconds importing in all, seconds
    by top-level package, how many of this project's modules had no cached bytecode)."""
    port, log = free_port(), workdir / "importtime.log"
    with open(log, "wb") as out:
        serve = [sys.executable, "-X", "importtime", "-m", "pharos.cli", "serve", "--no-supervise"]
        proc = subprocess.Popen([*serve, "--port", str(port)], cwd=workdir, env=_env(), stdout=out,
                                stderr=subprocess.STDOUT)  # fmt: skip
    try:
        _wait_ready(port, proc, log)
    finally:
        proc.terminate()
        proc.wait(15)
    by_package: dict[str, float] = defaultdict(float)
    uncached = 0
    for self_us, _, name in IMPORT_LINE.findall(log.read_text(errors="replace")):
        by_package[name.split(".")[0]] += int(self_us) / 1e6
        uncached += _uncached(name)
    return sum(by_package.values()), dict(by_package), uncached


def _uncached(module: str) -> bool:
    """Whether ``module`` is one of this project's and has no bytecode cache (it is compiled from
    source at every start: PYTHONDONTWRITEBYTECODE, or a tree that cannot be written)."""
    import importlib.util

    path = ROOT.joinpath(*module.split("."))
    source = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    if not source.is_file():
        return False
    cached = Path(importlib.util.cache_from_source(str(source)))
    return not cached.exists() or cached.stat().st_mtime < source.stat().st_mtime


def _load() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "?"


def _spread(values: list[float]) -> str:
    return f"median {statistics.median(values):5.2f} s  max {max(values):5.2f} s" if values else "-"


def _medians(rows: list[dict[str, float]]) -> dict[str, float]:
    names = list(dict.fromkeys(name for row in rows for name in row))
    return {n: statistics.median(row[n] for row in rows if n in row) for n in names}


def run_start_benchmark(runs: int, restarts: int, importtime: bool) -> None:
    print(f"pharos bench start: {runs} cold starts of `pharos serve` (its defaults), {restarts} kill -9 of "
          f"its worker after each; load average {_load()} (1, 5, 15 min)")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="pharos-bench-start-") as tmp:
        starts = [one_start(restarts, Path(tmp)) for _ in range(runs)]
        _report(starts)
        if importtime:
            _report_imports(Path(tmp))
    print(f"  load average at the end {_load()}")


def _report(starts: list[Start]) -> None:
    cpu = [s.cpu_s for s in starts if s.cpu_s is not None]
    before_fork = statistics.median(s.cpu_before_fork_s for s in starts)
    _row("cold start, exec → /readyz ready", _spread([s.ready_s for s in starts]))
    _row("kill -9 of the worker → /readyz ready", _spread([r for s in starts for r in s.restarts_s]))
    _row("  of which its fork → ready", _spread([f for s in starts for f in s.forked_to_ready_s]))
    # (what a busy machine inflates less than the times)
    _row("CPU on a cold start's way", f"{_spread(cpu)}  (before the fork: {before_fork:.2f} s)")
    _row("CPU on a restart's way", _spread([c for s in starts for c in s.restart_cpu_s]))
    print("  a cold start's steps (medians; the worker's log line, its answer to /readyz after it):")
    before = statistics.median(s.ready_s - sum(s.steps.values()) for s in starts if s.steps)
    _row(f"  exec → {starts[0].began}", f"{before:5.2f} s")
    for name, took in _medians([s.steps for s in starts]).items():
        _row(f"  {name}", f"{took:5.2f} s")
    if restart_steps := _medians([row for s in starts for row in s.restart_steps]):
        print("  a restart's steps (medians): " + _listed(restart_steps, " s"))


def _report_imports(workdir: Path) -> None:
    total, by_package, uncached = import_times(workdir)
    top = dict(sorted(by_package.items(), key=lambda kv: -kv[1])[:12])
    print(f"  imports of one unsupervised start (-X importtime): {total:.2f} s; " + _listed(top))
    if uncached:
        flag = os.environ.get("PYTHONDONTWRITEBYTECODE", "")
        print(f"  {uncached} of this project's modules have no cached bytecode: they are compiled at every "
              f"start (PYTHONDONTWRITEBYTECODE={flag!r})")  # fmt: skip


def _row(label: str, value: str) -> None:
    print(f"  {label:40s} {value}")


def _listed(seconds: dict[str, float], unit: str = "") -> str:
    return ", ".join(f"{name} {s:.2f}{unit}" for name, s in seconds.items())
