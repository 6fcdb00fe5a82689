"""The operator dashboard in a real browser: the system Chromium (Playwright) against a live
``pharos serve`` with a small simulated fleet that follows its leases over REST.

Screenshots go to ``test-artifacts/dashboard/``; with ``PHAROS_UPDATE_SCREENSHOT=1`` the live view
also becomes ``docs/figures/dashboard.png``, and a zoned instance's with a silent zone
``docs/figures/dashboard_zones.png``.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright import sync_api
from redis_server import redis_url  # noqa: F401  (fixture)
from service_server import ROOT, Server

from evaluation.trajectory import HumanState, Step, TrajectoryWriter, UavState

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():  # never skip silently: `make test` installs it (apt-get install -y chromium)
    raise RuntimeError("the dashboard tests drive /usr/bin/chromium: apt-get install -y chromium")

ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run",
    "--enable-unsafe-swiftshader",  # WebGL on the CPU (SwiftShader), without the fallback warning
]  # fmt: skip
ARTIFACTS = ROOT / "test-artifacts" / "dashboard"
FLEET = 20
ROGUES = ("rogue-a", "rogue-b")  # report from one cell: a conflict that lasts
ROGUE_AT = [60.0, 55.0, 30.5]
REPLAY_STEPS = 40
WAIT = 60.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""
WALKERS = [{"id": f"walker-{i}", "position": [10.0 * i, 0.0], "velocity": [0.5, 0.0]} for i in range(3)]
WALKERS_EVERY = 20.0
"""Seconds between the pilot's reports of the walkers (each lives 60 s, the server's longest TTL)."""


def write_trajectory(path: Path, steps: int, uavs: int, overlap_last: bool) -> Path:
    """UAVs flying +x in rows at 28.5 m; with ``overlap_last`` the last step gives u1 u0's lease."""
    with TrajectoryWriter(path, scenario="test-grid", controller="scripted") as w:
        for t in range(steps):
            states = []
            for i in range(uavs):
                x, y = -40.0 + (i % 40) * 2 + t, -40.0 + (i // 40) * 2
                lo, hi = [x - 0.5, y - 0.5, 28.0], [x + 1.5, y + 0.5, 29.0]
                if overlap_last and i == 1 and t == steps - 1:
                    lo, hi = states[0].lease["min"], states[0].lease["max"]
                states.append(
                    UavState(f"u{i}", [x, y, 28.5], [10.0, 0, 0], [40.0, y, 28.5], 1, {"min": lo, "max": hi})
                )
            humans = [HumanState("p0", [float(t) / 4, 3.0], [2.5, 0.0])]
            w.write(Step(t=t, uavs=states, humans=humans, arrivals=["u2"] if t == steps - 1 else []))
    return path


class FleetPilot(threading.Thread):
    """Flies every UAV to the far cell of each new lease, back and forth between two points, and
    reports every UAV's position each round (≥ 10 Hz); the rogues keep reporting one shared cell;
    the walkers are reported again now and then, however long the test takes. While ``park`` is
    set, each UAV's destination is where it was (so it arrives and hovers)."""

    def __init__(self, server: Server, starts: dict, goals: dict):
        super().__init__(daemon=True)
        self.server, self.starts, self.goals = server, starts, goals
        self.halt = threading.Event()
        self.park = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._fly()
        except BaseException as e:  # seen by the test, not lost in the thread
            self.error = e

    def _fly(self) -> None:
        admin = self.server.client()
        at = dict(self.starts) | dict.fromkeys(ROGUES, ROGUE_AT)
        seen: dict[str, int] = {}
        parked = False
        walkers_at = time.monotonic()
        while not self.halt.is_set():
            if time.monotonic() - walkers_at >= WALKERS_EVERY:
                walkers_at = time.monotonic()
                r = admin.post("/v1/pedestrians", json={"pedestrians": WALKERS, "ttl": 60})
                assert r.status_code == 200, r.text
            if self.park.is_set() != parked:
                parked = self.park.is_set()
                for uid in self.goals:
                    goal = at[uid] if parked else self.goals[uid]
                    r = admin.put(f"/v1/uavs/{uid}/destination", json={"position": goal})
                    assert r.status_code == 200, r.text
            for u in admin.get("/v1/airspace").json()["uavs"]:
                uid, lease = u["id"], u["lease"]
                if uid not in ROGUES and lease is not None and lease["tick"] > seen.get(uid, -1):
                    seen[uid] = lease["tick"]
                    at[uid] = lease["target"]
                admin.post(f"/v1/uavs/{uid}/telemetry", json={"position": at[uid]})
                if u["state"] == "arrived" and not parked:  # and back again
                    self.starts[uid], self.goals[uid] = self.goals[uid], self.starts[uid]
                    admin.put(f"/v1/uavs/{uid}/destination", json={"position": self.goals[uid]})
            time.sleep(0.02)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dashboard")
    (tmp / "run").mkdir()
    replay = write_trajectory(tmp / "run" / "trajectory.jsonl", REPLAY_STEPS, 3, overlap_last=True)
    # stale after 1 s, not 0.3: the pilot shares two CPUs with a browser rendering WebGL on them
    with Server(tmp, tick_ms=100, stale_ticks=10, replay=json.dumps([str(replay)])) as s:
        s.replay_file = replay
        yield s


@pytest.fixture(scope="module")
def fleet(server):
    admin = server.client()
    rng = np.random.default_rng(7)
    cells = rng.choice(120 * 100, size=2 * FLEET, replace=False)
    points = [[float(c % 120 - 60), float(c // 120 - 50), 26.5 + 2 * (k % 4)] for k, c in enumerate(cells)]
    starts = {f"uav-{i:02d}": points[i] for i in range(FLEET)}
    goals = {f"uav-{i:02d}": points[FLEET + i] for i in range(FLEET)}
    for uid in starts:
        r = admin.post("/v1/uavs", json={"id": uid, "position": {"position": starts[uid]},
                                         "destination": {"position": goals[uid]}})  # fmt: skip
        assert r.status_code == 201, r.text
        assert admin.post(f"/v1/uavs/{uid}/telemetry", json={"position": starts[uid]}).status_code == 204
    for uid in ROGUES:
        assert admin.post("/v1/uavs", json={"id": uid}).status_code == 201
    assert admin.post("/v1/pedestrians", json={"pedestrians": WALKERS, "ttl": 60}).status_code == 200
    pilot = FleetPilot(server, starts, goals)
    pilot.start()
    yield pilot
    pilot.halt.set()
    pilot.join(5)
    assert pilot.error is None, f"the fleet pilot failed: {pilot.error!r}"


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield b
        b.close()


class Page:
    """A fresh tab that records console errors, page errors and requests off the server's origin."""

    def __init__(self, browser, server: Server):
        self.page = browser.new_page(viewport={"width": 1280, "height": 800})
        self.errors: list[str] = []
        self.foreign: list[str] = []
        self.api: list[tuple[str, str | None]] = []  # (url, Authorization) of each REST call
        self.sockets: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on(
            "request",
            lambda r: (
                r.url.startswith((server.url, server.url.replace("http", "ws"), "data:"))
                or self.foreign.append(r.url)
            ),
        )
        self.page.on(
            "request",
            lambda r: "/v1/" in r.url and self.api.append((r.url, r.headers.get("authorization"))),
        )
        self.page.on("websocket", lambda ws: self.sockets.append(ws.url))
        self.page.goto(server.url + "/")

    def data(self, selector: str, name: str) -> str | None:
        return self.page.get_attribute(selector, f"data-{name}")

    def wait(self, js: str, timeout_s: float = WAIT) -> None:
        try:
            self.page.wait_for_function(f"() => {js}", timeout=timeout_s * 1000, polling=50)
        except sync_api.TimeoutError:  # say what was waited for, and what the page showed instead
            shown = self.page.evaluate(
                "() => ({scene: {...(document.getElementById('scene') || {}).dataset},"
                " states: window.pharos && window.pharos.fleet && window.pharos.fleet.metrics"
                " ? window.pharos.fleet.metrics.by_state : null})"
            )
            raise AssertionError(f"{timeout_s:g} s without {js}; the page: {shown}") from None

    def allow(self, text: str) -> None:
        """Forget the console errors that contain ``text`` (the browser logs refused requests)."""
        self.errors = [e for e in self.errors if text not in e]

    def login(self, token: str) -> None:
        self.page.fill("#token", token)
        self.page.click("#auth button[type=submit]")

    def close(self) -> None:
        self.page.close()
        assert not self.errors, f"console errors: {self.errors}"
        assert not self.foreign, f"fetched from elsewhere: {self.foreign}"


@pytest.fixture
def tab(browser, server):
    page = Page(browser, server)
    yield page
    page.close()


def operator_token(server: Server) -> str:
    r = server.client().post("/v1/tokens", json={"scope": "operator", "name": "dashboard test"})
    assert r.status_code == 201, r.text
    return r.json()["token"]


def snap(page, name: str):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path


def colours_near(page, point: dict, r: int = 10) -> np.ndarray:
    """(k, 3) RGB of the pixels within ``r`` of a point of the page, from a real screenshot (so
    through WebGL); a UAV flies a cell (~5 px here) per tick, so look around where it was."""
    png = page.screenshot(clip={"x": point["x"] - r, "y": point["y"] - r, "width": 2 * r, "height": 2 * r})
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int).reshape(-1, 3)


def until(check, what) -> None:
    """Poll ``check`` until it is true (``WAIT`` bounds a hang only); ``what`` it waits for is a
    string or a function that says it (with what it saw last)."""
    deadline = time.monotonic() + WAIT
    while not check():
        assert time.monotonic() < deadline, f"{WAIT:g} s without {what() if callable(what) else what}"
        time.sleep(0.1)


def shows(pixels: np.ndarray, colour: str) -> bool:
    """Some pixels are that colour (or a shade of it, lit or under a translucent lease)."""
    r, g, b = pixels.T
    match = {
        "red": (r > 150) & (r > 2 * g) & (r > 2 * b),
        "cyan": (g > r + 60) & (b > r + 60),
        "green": (g > r + 60) & (g > b + 30),
    }[colour]
    return bool(match.sum() >= 4)


def test_static_files_and_replay_routes(server):
    c = server.client()
    index = c.get("/")
    assert index.status_code == 200 and "text/html" in index.headers["content-type"]
    assert "default-src 'self'" in index.headers["content-security-policy"]
    js = c.get("/dashboard/js/main.js")
    assert js.status_code == 200 and "javascript" in js.headers["content-type"]
    assert js.headers["cache-control"] == "no-cache"
    again = c.get("/dashboard/js/main.js", headers={"If-None-Match": js.headers["etag"]})
    assert again.status_code == 304
    for bad in ("/dashboard/../settings.py", "/dashboard/%2e%2e/settings.py", "/dashboard/nope.js"):
        assert c.get(bad).status_code == 404, bad
    listed = c.get("/v1/replays").json()
    assert listed == [
        {"name": "trajectory.jsonl", "url": f"{server.url}/v1/replays/trajectory.jsonl",
         "bytes": server.replay_file.stat().st_size}
    ]  # fmt: skip
    body = c.get(listed[0]["url"])
    assert body.status_code == 200 and body.text == server.replay_file.read_text()
    assert c.get("/v1/replays/other.jsonl").json()["detail"][0]["field"] == "name"
    assert server.client("wrong").get("/v1/replays").status_code == 401
    feed = c.post("/v1/tokens", json={"scope": "feed", "name": "f"}).json()["token"]
    assert server.client(feed).get(listed[0]["url"]).status_code == 403


def test_replay_names_are_the_shortest_unique_tails(tmp_path):
    from service.api.dashboard import replay_names

    a, b, c = tmp_path / "x" / "run" / "t.jsonl", tmp_path / "y" / "run" / "t.jsonl", tmp_path / "z.jsonl"
    assert replay_names([a, b, c, a]) == {"x/run/t.jsonl": a, "y/run/t.jsonl": b, "z.jsonl": c}


def test_a_refused_token_says_so(tab):
    tab.wait("document.getElementById('message').textContent.includes('Paste an operator or admin token')")
    tab.login("not-a-token")
    tab.wait("document.getElementById('message').textContent.startsWith('401')")
    assert tab.data("#connection", "state") == "refused"
    tab.allow("status of 401")


def test_live_fleet(tab, server, fleet):
    t0 = time.monotonic()
    token = operator_token(server)
    admin = server.client()
    before_tick, before = admin.get("/v1/metrics").json()["tick"], time.time()
    tab.login(token)
    n = FLEET + len(ROGUES)
    tab.wait(f"document.getElementById('scene').dataset.visibleUavs == {n}")
    tab.wait("document.getElementById('stat-conflicts').dataset.value > 0")  # the rogues
    assert {auth for _, auth in tab.api} == {f"Bearer {token}"}
    assert {u for u, _ in tab.api} >= {f"{server.url}/v1/{p}" for p in ("airspace/map", "metrics/history")}
    assert tab.sockets == [f"{server.url.replace('http', 'ws')}/v1/airspace/ws?access_token={token}"]
    page = tab.page
    positions = f"Array.from(window.pharos.scene.view.pos.slice(0, {3 * n}))"
    first = np.reshape(page.evaluate(positions), (n, 3))
    shot1 = snap(page, "live-1")

    def moved() -> bool:  # on screen, half the fleet by more than half a cell (at the pilot's pace)
        now = np.reshape(page.evaluate(positions), (n, 3))
        return (np.linalg.norm(now - first, axis=1) > 0.5).sum() >= FLEET // 2

    until(moved, "UAVs moving on screen")
    shot2 = snap(page, "live-2")
    assert shot1.read_bytes() != shot2.read_bytes()

    # the stats panel says what GET /v1/airspace says (to within a tick's change), the rogues'
    # conflict included
    compared: list = []

    def panel_agrees() -> bool:
        air = admin.get("/v1/airspace").json()
        shown = {k: page.get_attribute(f"#stat-{k}", "data-value") for k in ("uavs", "conflicts")}
        truth = {"uavs": str(len(air["uavs"])), "conflicts": str(air["metrics"]["conflicts"])}
        compared[:] = [shown, truth]
        return shown == truth and air["metrics"]["uavs"] == n and air["metrics"]["conflicts"] >= 1

    until(panel_agrees, lambda: f"the panel showing the airspace's UAVs and conflicts (last: {compared})")
    tab.wait("document.getElementById('scene').dataset.conflictLeases >= 1")  # drawn in red
    tab.wait(f"document.getElementById('scene').dataset.leases == {n}")
    tab.wait("document.getElementById('scene').dataset.humans == 3")
    assert tab.data("#stat-humans", "value") == "3"

    # colours as drawn, with the fleet parked (a UAV crosses ~5 px a tick here): the UAV that stands
    # most apart on screen among those above the roofs (nothing hides them from the camera there)
    # is green once it has arrived, the rogues red
    fleet.park.set()
    tab.wait(f"window.pharos.fleet.metrics.by_state.arrived == {FLEET}")
    chosen: list[str] = []

    def coloured() -> bool:  # once its positions and states are drawn
        where = page.evaluate(
            "(({ scene: s, screenOf }) =>"
            " s.view.ids.map((id, i) => [id, screenOf(id), s.view.pos[3 * i + 2]]))(window.pharos)"
        )
        pts = {uid: (p["x"], p["y"]) for uid, p, z in where if p and uid not in ROGUES and z > 24.5}
        uid = max(pts, key=lambda u: min(np.hypot(*np.subtract(pts[u], p)) for v, p in pts.items() if v != u))
        chosen[:] = [uid]
        green = shows(colours_near(page, page.evaluate(f"window.pharos.screenOf('{uid}')")), "green")
        return green and shows(
            colours_near(page, page.evaluate(f"window.pharos.screenOf('{ROGUES[1]}')")), "red"
        )

    until(coloured, "an arrived UAV drawn green and a rogue red")
    uid = chosen[0]
    screen = f"window.pharos.screenOf('{uid}')"
    page.mouse.click(**page.evaluate(screen))  # → its details
    page.wait_for_selector("#selection:not([hidden])", timeout=WAIT * 1000)
    assert page.text_content("#selection-id") == uid
    fields = page.text_content("#selection-fields")
    assert "Telemetry age" in fields and "Lease min" in fields and "Destination" in fields
    fleet.park.clear()
    tab.wait(f"window.pharos.fleet.metrics.by_state.active >= {FLEET // 2}")
    # two constraints for the picture, under the fleet (it flies at 26.5 m and up): one active, one
    # that starts in an hour
    later = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() + 3600))
    shown = [
        {"id": "crane-lift", "volume": {"box": {"min": [-12, -22, 0], "max": [4, -8, 20]}},
         "reason": "crane lift on the square"},
        {"id": "parade", "volume": {"box": {"min": [-6, 20, 0], "max": [4, 40, 12]}},
         "reason": "parade on Aleksanterinkatu", "start": later},
    ]  # fmt: skip
    try:
        for body in shown:
            r = admin.post("/v1/constraints", json=body)
            assert r.status_code == 201, r.text
        tab.wait("document.getElementById('scene').dataset.constraints == 2")
        page.wait_for_timeout(300)  # a frame with the selection marker for the picture
        shot = snap(page, "selected")
    finally:  # the other tests start without any
        for body in shown:
            admin.delete(f"/v1/constraints/{body['id']}")
    if os.environ.get("PHAROS_UPDATE_SCREENSHOT") == "1":
        shutil.copyfile(shot, ROOT / "docs" / "figures" / "dashboard.png")
    # the plot has a point per tick since the server started: the history it was seeded with (every
    # tick before the page connected), then one per stream frame (a slow page gets fewer: a frame
    # may stand for several ticks); without the seed it would have none from before the login
    times = page.evaluate("Array.from(window.pharos.plot.t)")
    seeded = sum(t < before for t in times)
    assert seeded >= 0.9 * before_tick - 5, (seeded, before_tick)
    print(f"live view: {time.monotonic() - t0:.1f} s")


def test_a_diff_lost_on_the_way_makes_the_page_ask_for_a_snapshot(tab, server, fleet):
    """A proxy between page and server drops one diff: the page applies no diff over the gap,
    sends one resync request, and the server's snapshot brings the view back."""
    sent: list[str] = []
    frames: list[dict] = []  # what reached the page

    def proxy(page_side) -> None:
        server_side = page_side.connect_to_server()

        def down(message) -> None:
            f = json.loads(message)
            if f["type"] == "diff" and len(frames) >= 3 and not any(x.get("dropped") for x in frames):
                frames.append(f | {"dropped": True})  # lost on the way
                return
            frames.append(f)
            page_side.send(message)

        def up(message) -> None:
            sent.append(message)
            server_side.send(message)

        server_side.on_message(down)
        page_side.on_message(up)

    tab.page.route_web_socket(re.compile(r".*/v1/airspace/ws.*"), proxy)
    tab.login(operator_token(server))
    deadline = time.monotonic() + WAIT
    while not (gap := [i for i, f in enumerate(frames) if f.get("dropped")]) or not any(
        f["type"] == "snapshot" for f in frames[gap[0] :]
    ):
        assert time.monotonic() < deadline, f"{WAIT:g} s without a snapshot after the gap; sent {sent}"
        tab.page.wait_for_timeout(50)  # the proxy's handlers run meanwhile
    again = next(f for f in frames[gap[0] :] if f["type"] == "snapshot")
    tab.wait(f"window.pharos.fleet.tick > {again['tick']}")  # diffs apply again after it
    assert [json.loads(m) for m in sent] == [{"type": "resync"}]  # once, however many diffs came
    n = FLEET + len(ROGUES)
    tab.wait(f"document.getElementById('scene').dataset.visibleUavs == {n}")


def test_replay_from_the_server_a_file_and_a_drop(tab, server):
    page = tab.page
    tab.login(operator_token(server))
    page.wait_for_selector("#replay-server:not([hidden])")
    page.click("#replay-load")
    tab.wait(f"document.getElementById('replay').dataset.steps == {REPLAY_STEPS}")
    assert tab.data("body", "mode") == "replay" and tab.data("#replay", "step") == "0"
    assert tab.data("#scene", "uavs") == "3" and tab.data("#scene", "conflict-leases") == "0"
    assert tab.data("#scene", "humans") == "1"
    page.select_option("#replay-speed", "16")
    page.click("#replay-play")
    tab.wait("document.getElementById('replay').dataset.state == 'ended'")
    assert tab.data("#replay", "step") == str(REPLAY_STEPS - 1)
    assert tab.data("#scene", "conflict-leases") == "2"  # the planted overlap, in red
    at = page.evaluate("['u0', 'u2'].map(id => window.pharos.screenOf(id))")
    until(lambda: shows(colours_near(page, at[0], 4), "red"), "overlapping leases drawn red")
    until(lambda: shows(colours_near(page, at[1], 4), "green"), "a UAV arriving drawn green")
    snap(page, "replay-end")

    # the slider seeks; back to live shows the fleet again
    page.fill("#replay-slider", "5")
    assert tab.data("#replay", "step") == "5"
    page.click("#replay-exit")
    assert tab.data("body", "mode") == "live"

    # a file from the picker, then a bigger one dropped on the page (1,000 UAVs)
    page.set_input_files("#replay-file", str(server.replay_file))
    tab.wait(f"document.getElementById('replay').dataset.steps == {REPLAY_STEPS}")
    big = write_trajectory(server.replay_file.with_name("big.jsonl"), 10, 1000, overlap_last=False)
    page.evaluate(
        """text => {
            const data = new DataTransfer();
            data.items.add(new File([text], "big.jsonl"));
            window.dispatchEvent(new DragEvent("drop", {dataTransfer: data, cancelable: true}));
        }""",
        big.read_text(),
    )
    tab.wait("document.getElementById('replay').dataset.steps == 10")
    assert tab.data("#scene", "uavs") == "1000"
    page.click("#replay-play")
    tab.wait("document.getElementById('replay').dataset.state == 'ended'")
    assert tab.data("#scene", "leases") == "1000"
    snap(page, "replay-1000")


def test_a_broken_trajectory_names_its_line(tab, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"format": "pharos.trajectory/1", "scenario": "s", "controller": "c"}\n{"t": 0}\n')
    tab.page.set_input_files("#replay-file", str(bad))
    tab.wait("document.getElementById('message').textContent.includes('line 2')")
    assert tab.data("body", "mode") == "live"


# --- constraints and the audit log ---------------------------------------------------------------

LOW = (0.0, 8.0)
"""The z band of the tests' constraints: under every UAV of the fleet (they fly at 26.5 m and up),
so no lease of theirs meets one and no destination of theirs is refused."""


def box(lo: tuple[float, float], hi: tuple[float, float]) -> dict:
    return {"box": {"min": [*lo, LOW[0]], "max": [*hi, LOW[1]]}}


def listed(page) -> dict[str, str]:
    """The constraints panel's rows: id → data-active."""
    return page.evaluate(
        "Object.fromEntries(Array.from(document.querySelectorAll('#constraint-list li'),"
        " li => [li.dataset.id, li.dataset.active]))"
    )


def drawn(page) -> dict[str, bool]:
    """What the scene draws: constraint id → active."""
    return page.evaluate(
        "Object.fromEntries(window.pharos.scene.constraintMeshes.map(c => [c.id, c.active]))"
    )


def audited(page, detail: bool = False) -> list[tuple[str, ...]]:
    """The audit panel's rows: (by, action, target), newest first; with ``detail``, also the line
    under the target (a command's count of UAVs, a priority, the reason)."""
    rows = page.evaluate(
        "Array.from(document.querySelectorAll('#audit-rows tr[data-action]'), tr => [tr.cells[1].textContent,"
        " tr.cells[2].textContent, tr.cells[3].textContent, tr.nextElementSibling"
        " && tr.nextElementSibling.classList.contains('detail') ? tr.nextElementSibling.textContent : ''])"
    )
    return [tuple(row if detail else row[:3]) for row in rows]


def test_constraints_drawn_created_and_deleted_from_the_page_and_audited(tab, server, fleet):
    admin = server.client()
    assert "constraints" in admin.get("/v1/airspace").json(), "this server serves no constraints"
    r = admin.post("/v1/tokens", json={"scope": "operator", "name": "dashboard constraints"})
    assert r.status_code == 201, r.text
    operator, operator_id = r.json()["token"], r.json()["id"]
    try:
        page = tab.page
        tab.login(operator)
        page.wait_for_selector("#constraints:not([hidden])", timeout=WAIT * 1000)
        page.wait_for_selector("#audit:not([hidden])", timeout=WAIT * 1000)

        # made over REST: listed and drawn (the stream's list), the one with a future start apart
        later = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() + 3600))
        for body in (
            {"id": "rest-1", "volume": box((-70, -60), (-55, -45)), "reason": "crane lift, REST"},
            {"id": "later-1", "volume": box((55, 45), (70, 60)), "reason": "parade", "start": later},
        ):
            r = admin.post("/v1/constraints", json=body)
            assert r.status_code == 201, r.text
        admin_id = r.json()["created_by"]  # the admin token's id
        until(
            lambda: listed(page) == {"rest-1": "true", "later-1": "false"},
            lambda: f"both listed ({listed(page)})",
        )
        until(
            lambda: drawn(page) == {"rest-1": True, "later-1": False}, lambda: f"both drawn ({drawn(page)})"
        )
        assert tab.data("#scene", "constraints") == "2" and tab.data("#scene", "active-constraints") == "1"
        label = page.locator("#scene .constraint-label[data-id='rest-1']")
        assert "crane lift, REST" in label.text_content() and label.is_visible()
        assert "active" in page.text_content("#constraint-list li[data-id='rest-1'] .status")
        assert "from" in page.text_content("#constraint-list li[data-id='later-1'] .status")

        # from the form, its ground corners picked in the scene: the server has it, made by this token
        lo, hi = (20.0, -60.0), (35.0, -45.0)
        page.click("#constraint-pick")
        for corner in (hi, lo):
            at = page.evaluate(f"window.pharos.screenAt([{corner[0]}, {corner[1]}, 0])")
            page.mouse.click(at["x"], at["y"])
        picked = [float(page.input_value(f"#constraint-{k}")) for k in ("min-x", "min-y", "max-x", "max-y")]
        assert np.allclose(picked, [*lo, *hi], atol=1.0), picked
        page.fill("#constraint-min-z", str(LOW[0]))
        page.fill("#constraint-max-z", str(LOW[1]))
        page.fill("#constraint-id", "form-1")
        page.fill("#constraint-reason", "made on the page")
        page.click("#constraint-form button[type=submit]")
        until(lambda: admin.get("/v1/constraints/form-1").status_code == 200, "form-1 on the server")
        made = admin.get("/v1/constraints/form-1").json()
        assert made["created_by"] == operator_id and made["reason"] == "made on the page" and made["active"]
        assert np.allclose(made["volume"]["box"]["min"][:2], lo, atol=1.0), made["volume"]
        until(lambda: "form-1" in drawn(page) and "form-1" in listed(page), "form-1 drawn and listed")

        # a refusal shows the server's own words next to the form
        body = {"id": "form-1", "volume": box((0, 0), (5, 5)), "reason": "taken"}
        refusal = admin.post("/v1/constraints", json=body)
        assert refusal.status_code == 409, refusal.text
        for name, value in (("id", "form-1"), ("reason", "taken"), ("min-x", "0"), ("min-y", "0"),
                            ("max-x", "5"), ("max-y", "5")):  # fmt: skip
            page.fill(f"#constraint-{name}", value)
        page.click("#constraint-form button[type=submit]")
        page.wait_for_selector("#constraint-error[data-kind=error]", timeout=WAIT * 1000)
        assert page.text_content("#constraint-error") == refusal.json()["error"]
        tab.allow("status of 409")

        # deleted from the page (a second click confirms): gone from the server, the list and the scene
        button = "#constraint-list li[data-id='rest-1'] button.delete"
        page.click(button)
        assert admin.get("/v1/constraints/rest-1").status_code == 200  # one click only arms it
        page.click(button)
        until(lambda: admin.get("/v1/constraints/rest-1").status_code == 404, "rest-1 deleted")
        until(
            lambda: "rest-1" not in drawn(page) and "rest-1" not in listed(page), "rest-1 gone from the page"
        )

        # the audit panel: both of the page's actions, by its token, newest first
        mine = [("constraint.delete", "rest-1"), ("constraint.create", "form-1")]
        until(
            lambda: [(a, t) for by, a, t in audited(page) if by == operator_id] == mine,
            lambda: f"the page's actions in the audit panel ({audited(page)})",
        )
        assert (admin_id, "constraint.create", "later-1") in audited(page)
        assert any(f"{server.url}/v1/audit?count=50" == u for u, _ in tab.api)

        # a deletion over REST reaches the page by the stream
        for cid in ("later-1", "form-1"):
            assert admin.delete(f"/v1/constraints/{cid}").status_code == 200
        until(lambda: drawn(page) == {} and listed(page) == {}, lambda: f"nothing drawn ({drawn(page)})")
        assert tab.data("#scene", "constraints") == "0"
        snap(page, "constraints")
    finally:  # the other tests start without any
        for cid in ("rest-1", "later-1", "form-1"):
            admin.delete(f"/v1/constraints/{cid}")


def test_a_server_without_constraints_gets_no_constraint_panels(tab, server):
    """An older server (no "constraints" in /v1/airspace nor in the stream): no panels, and nothing
    asked of /v1/constraints or /v1/audit (whose 404s the console would show)."""

    def strip(route) -> None:
        response = route.fetch()
        body = response.json()
        body.pop("constraints", None)
        route.fulfill(response=response, body=json.dumps(body))

    def proxy(page_side) -> None:
        server_side = page_side.connect_to_server()

        def down(message) -> None:
            f = json.loads(message)
            f.pop("constraints", None)
            page_side.send(json.dumps(f))

        server_side.on_message(down)
        page_side.on_message(server_side.send)

    tab.page.route(re.compile(r".*/v1/airspace$"), strip)
    tab.page.route_web_socket(re.compile(r".*/v1/airspace/ws.*"), proxy)
    tab.login(operator_token(server))
    tab.wait("window.pharos.fleet.tick >= 0")
    tick = tab.page.evaluate("window.pharos.fleet.tick")
    tab.wait(f"window.pharos.fleet.tick > {tick + 5}")  # the stream's frames came and went
    assert tab.page.is_hidden("#constraints") and tab.page.is_hidden("#audit")
    assert not [u for u, _ in tab.api if "/v1/constraints" in u or "/v1/audit" in u]


# --- operators' controls -------------------------------------------------------------------------


def chips(page) -> list[str]:
    """The ids the controls panel has selected."""
    return page.evaluate(
        "Array.from(document.querySelectorAll('#controls-selection li'), li => li.dataset.id)"
    )


def field(page, name: str) -> str | None:
    """What the selected UAV's details say under ``name``."""
    return page.evaluate(
        "name => { const dt = Array.from(document.querySelectorAll('#selection-fields dt'))"
        ".find(d => d.textContent === name); return dt ? dt.nextElementSibling.textContent : null; }",
        name,
    )


def refusal_text(response) -> str:
    """What the page shows of a refusal: the server's error, and for a 422 each field's message."""
    body = response.json()
    if response.status_code != 422:
        return body["error"]
    return body["error"] + ": " + "; ".join(f"{d['field']} — {d['message']}" for d in body["detail"])


def test_hold_resume_land_all_priority_and_emergency_from_the_page_and_audited(tab, server, fleet):
    admin = server.client()
    r = admin.post("/v1/tokens", json={"scope": "operator", "name": "dashboard controls"})
    assert r.status_code == 201, r.text
    operator, operator_id = r.json()["token"], r.json()["id"]
    n = FLEET + len(ROGUES)
    uid = "uav-03"
    page = tab.page

    def uav() -> dict:
        return admin.get(f"/v1/uavs/{uid}").json()

    def audit_has(entry: tuple[str, ...]):
        until(
            lambda: entry in audited(page, detail=True),
            lambda: f"{entry} in the audit panel ({audited(page, True)[:6]})",
        )

    try:
        tab.login(operator)
        page.wait_for_selector("#controls:not([hidden])", timeout=WAIT * 1000)
        tab.wait(f"document.getElementById('controls-total').textContent == '{n} UAVs'")
        legend = set(
            page.evaluate("Array.from(document.querySelectorAll('#legend li'), li => li.dataset.label)")
        )
        assert {"UAV held", "UAV landing", "UAV landed", "UAV in emergency"} <= legend, legend
        assert chips(page) == [] and page.is_disabled("#controls-hold")

        # a click on a UAV in the scene selects it for the controls; Clear drops it
        tab.wait(f"document.getElementById('scene').dataset.visibleUavs == {n}")
        page.mouse.click(**page.evaluate(f"window.pharos.screenOf('{uid}')"))
        page.wait_for_selector("#selection:not([hidden])", timeout=WAIT * 1000)
        assert chips(page) == [page.text_content("#selection-id")]
        page.click("#controls-clear")
        assert chips(page) == [] and page.is_disabled("#controls-hold")

        # found by id: selected, its details shown with its priority, emergency and command
        page.fill("#controls-find", uid)
        page.press("#controls-find", "Enter")
        until(lambda: chips(page) == [uid], lambda: f"{uid} selected ({chips(page)})")
        assert page.text_content("#selection-id") == uid
        tab.wait("document.getElementById('uav-controls').hidden === false")
        assert field(page, "Priority") == "0" and field(page, "Emergency") == "no"
        assert field(page, "Command").startswith("none")

        # a refusal shows the server's words (a reason longer than it takes, set past the field's limit)
        long = "x" * 501
        page.evaluate(f"document.getElementById('controls-reason').value = '{long}'")
        page.click("#controls-hold")
        page.wait_for_selector("#controls-note[data-kind=error]", timeout=WAIT * 1000)
        refused = admin.post("/v1/commands", json={"command": "hold", "uavs": [uid], "reason": long})
        assert refused.status_code == 422, refused.text
        assert page.text_content("#controls-note") == refusal_text(refused)
        assert uav()["command"] is None
        tab.allow("status of 422")

        # hold, with a reason: the server has it, the page says so, the audit panel shows who and why
        page.fill("#controls-reason", "checking the page")
        page.click("#controls-hold")
        until(lambda: uav()["command"] == "hold", f"{uid} held")
        page.wait_for_selector("#controls-note[data-kind=ok]", timeout=WAIT * 1000)
        audit_has((operator_id, "command.hold", uid, "1 UAV · “checking the page”"))
        tab.wait("document.getElementById('selection-fields').textContent.includes('held')")  # its state
        assert field(page, "Command") == "hold"

        # resume
        page.click("#controls-resume")
        until(lambda: uav()["command"] is None, f"{uid} resumed")
        audit_has((operator_id, "command.resume", uid, "1 UAV"))

        # land all: the first click only arms the button, the second sends
        page.click("#controls-land-all")
        assert page.get_attribute("#controls-land-all", "data-armed") == "true"
        assert "Confirm" in page.text_content("#controls-land-all")
        assert all(u["command"] is None for u in admin.get("/v1/uavs").json())
        page.click("#controls-land-all")
        until(
            lambda: [u["command"] for u in admin.get("/v1/uavs").json()] == ["land"] * n, "every UAV landing"
        )
        assert page.get_attribute("#controls-land-all", "data-armed") is None
        audit_has((operator_id, "command.land", "all", f"{n} UAVs"))
        tab.wait("(window.pharos.fleet.metrics.by_state.landing || 0)"
                 " + (window.pharos.fleet.metrics.by_state.landed || 0) > 0")  # fmt: skip
        snap(page, "land-all")
        page.click("#controls-resume-all")
        page.click("#controls-resume-all")
        until(lambda: all(u["command"] is None for u in admin.get("/v1/uavs").json()), "every UAV resumed")
        audit_has((operator_id, "command.resume", "all", f"{n} UAVs"))

        # priority: refused out of range (the server's words), then set
        page.fill("#uav-priority", "1001")
        page.click("#uav-priority-set")
        page.wait_for_selector("#uav-note[data-kind=error]", timeout=WAIT * 1000)
        refused = admin.put(f"/v1/uavs/{uid}/priority", json={"priority": 1001})
        assert refused.status_code == 422 and page.text_content("#uav-note") == refusal_text(refused)
        tab.allow("status of 422")
        page.fill("#uav-priority", "7")
        page.click("#uav-priority-set")
        until(lambda: uav()["priority"] == 7, f"{uid} at priority 7")
        audit_has((operator_id, "uav.priority", uid, "priority 7 (was 0)"))
        until(lambda: field(page, "Priority") == "7", "priority 7 in the details")

        # an emergency: a reason is asked for; declared, it stands out in the scene; then ended
        page.click("#uav-emergency-declare")
        page.wait_for_selector("#uav-note[data-kind=error]", timeout=WAIT * 1000)
        assert "reason" in page.text_content("#uav-note") and uav()["emergency"] is False
        page.fill("#uav-emergency-reason", "motor failure")
        page.click("#uav-emergency-declare")
        until(lambda: uav()["emergency"] is True, f"{uid} in an emergency")
        tab.wait(f"document.getElementById('scene').dataset.emergencyIds == '{uid}'")
        audit_has((operator_id, "uav.emergency", uid, "emergency declared · “motor failure”"))
        until(
            lambda: "motor failure" in (field(page, "Emergency") or ""),
            "the emergency's reason in the details",
        )
        assert page.is_visible("#uav-emergency-end") and page.is_hidden("#uav-emergency-declare")
        assert page.get_attribute(f"#controls-selection li[data-id='{uid}']", "data-emergency") == "true"
        page.wait_for_timeout(300)  # a frame with the marker for the picture
        snap(page, "emergency")
        for panel in ("selection", "controls", "audit"):  # the side panels, scrolled into view
            page.locator(f"#{panel}").screenshot(path=str(ARTIFACTS / f"emergency-{panel}.png"))
        page.click("#uav-emergency-end")
        until(lambda: uav()["emergency"] is False, f"{uid}'s emergency over")
        tab.wait("document.getElementById('scene').dataset.emergencies == 0")
        audit_has((operator_id, "uav.emergency_end", uid, "emergency over"))
        assert field(page, "Emergency") == "no" and page.is_visible("#uav-emergency-declare")
    finally:  # the fleet flies on for whatever comes next
        admin.post("/v1/commands", json={"command": "resume", "all": True})
        admin.delete(f"/v1/uavs/{uid}/emergency")
        admin.put(f"/v1/uavs/{uid}/priority", json={"priority": 0})


# --- a zoned airspace ----------------------------------------------------------------------------


def test_a_zone_without_a_ticking_owner_shows_on_a_zoned_instances_dashboard(browser, tmp_path, redis_url):  # noqa: F811
    """One zone held by an instance that never ticks (a key taken in the store, as a dead
    instance's is until its TTL runs out): the dashboard names it, in red, until it is let go
    and the live instance takes it. The constraint, audit and control panels are there, as on one
    instance."""
    from service.store.zones import RedisZones

    prefix = f"zoned-dash-{os.getpid()}-{time.monotonic_ns()}:"
    store = RedisZones.from_url(redis_url, prefix)
    ghost = store.acquire("1.1", "ghost", 600_000)
    assert ghost
    zoned = Server(tmp_path, redis_url=redis_url, redis_prefix=prefix, zone_size=40, zone_ttl_ms=1500,
                   supervise="false", instance_id="live")  # fmt: skip
    with zoned:
        admin = zoned.client()
        until(lambda: sum(z["owner"] == "live" for z in admin.get("/v1/zones").json()) == 15,
              "the live instance holding the 15 free zones")  # fmt: skip
        for k, at in enumerate(([-60.5, -50.5, 25.5], [30.5, 20.5, 25.5])):
            assert (
                admin.post("/v1/uavs", json={"id": f"z{k}", "position": {"position": at}}).status_code == 201
            )
            assert admin.post(f"/v1/uavs/z{k}/telemetry", json={"position": at}).status_code == 204
        page = Page(browser, zoned)
        try:
            page.login(zoned.admin_token)
            page.wait("document.getElementById('stat-zones').textContent.includes('1.1 (ghost silent)')")
            zones = page.page.locator("#stat-zones")
            assert zones.is_visible() and "alarm" in (zones.get_attribute("class") or "")
            assert "16 zones of 40 m on 1 instance" in zones.text_content()
            page.wait("window.pharos.fleet.view().ids.length === 2")
            shot = snap(page.page, "zoned-silent-zone")
            if os.environ.get("PHAROS_UPDATE_SCREENSHOT") == "1":
                shutil.copyfile(shot, ROOT / "docs" / "figures" / "dashboard_zones.png")
            assert store.release("1.1", "ghost", ghost)
            page.wait("document.getElementById('stat-zones').textContent.includes('all ticking')")
            assert "alarm" not in (zones.get_attribute("class") or "")
            for panel in ("constraints", "audit", "controls"):  # (a zoned airspace has them all)
                page.wait(f"!document.getElementById('{panel}').hidden")
        finally:
            page.close()
        store.close()
