"""The operator stream's frames: every socket starts with a snapshot and never gets a diff over a
frame it did not see, whatever the timing (a real server with 100 sockets opened at once, and the
publish logic against a fake engine under arbitrary orders of ticks, sends and connects)."""

from __future__ import annotations

import asyncio
import json
import time
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_server import Server
from websockets.asyncio.client import connect

from service.operator_stream import ROW_AGE, UAV_FIELDS, OperatorStream
from service.sockets import Mailbox

TICK_MS = 50
SOCKETS = 100
WAIT = 60.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("ops"), tick_ms=TICK_MS) as s:
        with s.client() as admin:
            for i in range(20):
                body = {"id": f"op{i}", "destination": {"position": [10.0, 10.0, 30.0]}}
                r = admin.post("/v1/uavs", json=body)
                assert r.status_code == 201, r.text
        yield s


def test_100_operator_sockets_opened_at_once_each_start_with_a_snapshot_and_see_no_gap(server):
    url = server.url.replace("http", "ws") + f"/v1/airspace/ws?access_token={server.admin_token}"

    async def watch(start: asyncio.Event) -> list[dict]:
        await start.wait()
        async with connect(url, max_size=None) as ws:
            frames = []
            deadline = time.monotonic() + WAIT
            # 20 ticks of frames, read as they come (some of these clients are slow: 100 share a core)
            while len(frames) < 2 or frames[-1]["tick"] < frames[0]["tick"] + 20:
                assert time.monotonic() < deadline, "no 20 ticks of frames"
                frames.append(json.loads(await asyncio.wait_for(ws.recv(), WAIT)))
            return frames

    async def main() -> list[list[dict]]:
        start = asyncio.Event()
        tasks = [asyncio.create_task(watch(start)) for _ in range(SOCKETS)]
        await asyncio.sleep(0)
        start.set()
        return await asyncio.gather(*tasks)

    streams = asyncio.run(main())
    first = [s[0]["type"] for s in streams]
    assert first.count("snapshot") == SOCKETS, f"{first.count('snapshot')} of {SOCKETS} began with a snapshot"
    for frames in streams:
        for before, f in pairwise(frames):
            assert f["type"] == "snapshot" or f["after"] == before["tick"], (before, f)
            assert f["tick"] > before["tick"]
    diffs = sum(f["type"] == "diff" for s in streams for f in s)
    assert diffs > SOCKETS  # the stream is mostly diffs: snapshots only where one is needed


def test_a_resync_request_gets_a_snapshot_and_other_messages_are_ignored(server):
    url = server.url.replace("http", "ws") + f"/v1/airspace/ws?access_token={server.admin_token}"

    async def main() -> list[dict]:
        async with connect(url, max_size=None) as ws:
            frames = [json.loads(await asyncio.wait_for(ws.recv(), WAIT))]
            while frames[-1]["type"] != "diff":
                frames.append(json.loads(await asyncio.wait_for(ws.recv(), WAIT)))
            await ws.send("hello")  # not JSON: ignored
            await ws.send(b"\x00")  # binary: ignored
            await ws.send('{"type": "resync"}')
            asked = len(frames)
            while frames[-1]["type"] != "snapshot" or len(frames) == asked:
                frames.append(json.loads(await asyncio.wait_for(ws.recv(), WAIT)))
            frames.append(json.loads(await asyncio.wait_for(ws.recv(), WAIT)))  # the stream goes on
            return frames

    frames = asyncio.run(main())
    assert frames[0]["type"] == "snapshot"
    for before, f in pairwise(frames):
        assert f["type"] == "snapshot" or f["after"] == before["tick"], (before, f)
    assert frames[-1]["tick"] > frames[-2]["tick"]


class FakeEngine:
    """What ``OperatorStream`` reads of the engine: ids by slot, their columns, the pedestrians,
    the constraints (none here)."""

    def __init__(self) -> None:
        self.tick = 0
        self.constraint_book = None
        self.constraints_tick = 0
        self.slot_of: dict[str, int] = {}
        self.rows: dict[str, list[float]] = {}
        self.humans: dict[str, tuple] = {}

    def uav_columns(self, slots: np.ndarray, now: float):
        ids = list(self.slot_of)
        m = np.array([self.rows[u] for u in ids], dtype=float).reshape(len(ids), len(UAV_FIELDS))
        return m, ["fresh"] * len(ids), ["normal"] * len(ids)

    def view(self) -> dict[str, list]:
        return {u: _key(r) for u, r in self.rows.items()}


def _key(row) -> list:
    """A row as the client compares it: without the telemetry age (a diff does not resend it)."""
    return [None if x is None or x != x else x for i, x in enumerate(row) if i != ROW_AGE]


class Client:
    """An operator client: the view it builds from the frames it reads, and its checks."""

    def __init__(self) -> None:
        self.last: dict | None = None
        self.view: dict[str, list] = {}

    def read(self, text: str, truth: dict[str, dict[str, list]]) -> None:
        f = json.loads(text)
        if self.last is None:
            assert f["type"] == "snapshot", "the first frame is a diff"
        if f["type"] == "snapshot":
            self.view = {}
        else:
            assert f["after"] == self.last["tick"], "a diff over a frame this client never saw"
        for u in f["removed"]:
            del self.view[u]
        for u, row in zip(f["uavs"]["id"], f["uavs"]["rows"], strict=True):
            self.view[u] = _key(row)
        assert self.view == truth[text], "the view built from the frames is not the airspace"
        self.last = f


#: what happens between and during ticks (the commoner ones twice); sockets are 0-2, so that the
#: ops on one socket meet often
OP_NAMES = "tick tick fail move move add remove connect connect take take take disconnect resync early"
OPS = st.lists(
    st.tuples(st.sampled_from(OP_NAMES.split()), st.integers(0, 2)),
    min_size=20,
    max_size=120,
)


@settings(max_examples=300, deadline=None)
@given(OPS)
def test_publish_never_gives_a_socket_a_diff_over_a_frame_it_missed(ops):
    """Many boxes, arbitrary orders of ticks, telemetry between ticks, takes, connects and resyncs:
    each client's first frame is a snapshot, every diff follows the frame it names, and the view a
    client builds is the airspace at the frame's tick."""
    engine = FakeEngine()
    stream = OperatorStream(engine, lambda: {})
    boxes: dict[int, tuple[Mailbox, Client]] = {}
    truth: dict[str, dict[str, list]] = {}  # each frame text -> the view it stands for
    uid = 0

    def build(**kw) -> None:
        """Record what each new frame in a mailbox stands for (built just now, from now's state)."""
        for box, _ in boxes.values():
            if box.latest is not None and box.latest not in truth:
                truth[box.latest] = engine.view()

    for op, n in ops:
        if op == "tick":
            engine.tick += 1
            stream.publish(engine.tick, {b for b, _ in boxes.values()})
            build()
        elif op == "fail":  # a tick that ran but published nothing
            engine.tick += 1
        elif op == "add":
            uid += 1
            engine.slot_of[f"u{uid}"] = uid
            engine.rows[f"u{uid}"] = [float(n)] * len(UAV_FIELDS)
        elif op == "move" and engine.rows:
            u = sorted(engine.rows)[n % len(engine.rows)]
            engine.rows[u] = [engine.rows[u][0] + (n % 3) - 1] * len(UAV_FIELDS)
        elif op == "remove" and engine.rows:
            u = sorted(engine.rows)[n % len(engine.rows)]
            del engine.rows[u], engine.slot_of[u]
        elif op == "connect" and n not in boxes:
            boxes[n] = (Mailbox(), Client())
            build()
        elif op == "early" and n in boxes:
            stream.snapshot_now(boxes[n][0])  # no tick came soon after the socket opened
            build()
        elif op == "take" and n in boxes and boxes[n][0].latest is not None:
            box, client = boxes[n]
            text, box.latest = box.latest, None
            client.read(text, truth)
        elif op == "resync" and n in boxes:
            boxes[n][0].tick = -1  # what the socket's reader does on {"type": "resync"}
        elif op == "disconnect" and n in boxes:
            del boxes[n]
