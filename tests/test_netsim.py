"""The lease protocol under a bad network (``service.netsim``), in simulated time only: the real
engine and ``LeaseFollower`` clients over a link that delays, reorders, loses and duplicates, with
clients that stall. Every check counts from the clients' side, independently of the engine."""

from __future__ import annotations

from collections import Counter
from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from airspace.osm import load_map
from airspace.policy import load_policy
from service.netsim import Link, Offer, ProtocolSim, Script, SimConfig, Summary, box_keys, cells_covered_twice
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
#: a perfect link down, a short fixed latency up: only what a test scripts goes wrong
CLEAN = Link(latency_ticks=0.0, jitter_ticks=0.0, loss=0.0, duplicate=0.0)
QUICK = Link(latency_ticks=0.3, jitter_ticks=0.0, loss=0.0, duplicate=0.0)


def simulate(**kw) -> tuple[ProtocolSim, Summary]:
    sim = ProtocolSim(WORLD, POLICY, SimConfig(**kw))
    return sim, sim.run()


def scripted(script: Script, ticks: int) -> ProtocolSim:
    """Three UAVs on a clean link, client 0 traced, plus the scripted events; the protocol held."""
    sim, summary = simulate(
        uavs=3, ticks=ticks, seed=3, up=QUICK, down=CLEAN, stall_rate=0.0, script=script, trace=frozenset({0})
    )
    assert summary.failures() == [], (summary.lines(), sim.incidents)
    assert sim.violations(0) == 0
    return sim


@cache
def moving_tick(after: int) -> int:
    """The first tick past ``after`` at which client 0 is issued a new version (it moves on)."""
    sim = scripted(Script(), after + 20)
    issued = [
        (round((t - sim.times[0]) / sim.period), v) for t, what, i, v, *_ in sim.trace if what == "issue"
    ]
    k = next(k for (k, v), (_, before) in zip(issued[1:], issued, strict=False) if k > after and v != before)
    return k


def offers(sim: ProtocolSim) -> list[tuple[float, int, str, Offer]]:
    return [(t, v, kind, outcome) for t, what, i, v, kind, outcome in sim.trace if what == "offer"]


def issues(sim: ProtocolSim) -> dict[int, tuple[int, str]]:
    """Tick → (version, kind) issued to client 0."""
    return {
        round((t - sim.times[0]) / sim.period): (v, kind)
        for t, what, i, v, kind, _ in sim.trace
        if what == "issue"
    }


# --- the vectorised checks against scalar references --------------------------------------------


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(*[st.integers(0, 12)] * 3, *[st.integers(0, 3)] * 3), min_size=1, max_size=8))
def test_box_keys_and_the_double_cover_count_match_scalar_loops(boxes):
    lo = np.array([b[:3] for b in boxes], dtype=np.int64)
    hi = lo + np.array([b[3:] for b in boxes], dtype=np.int64)
    keys, owner = box_keys(WORLD, lo, hi)
    cover: Counter[int] = Counter()
    for j, (a, b) in enumerate(zip(lo, hi, strict=True)):
        mine = sorted(
            int(WORLD.key(np.array([x, y, z])))
            for x in range(a[0], b[0])
            for y in range(a[1], b[1])
            for z in range(a[2], b[2])
        )
        assert sorted(keys[owner == j].tolist()) == mine
        cover.update(set(mine))
    assert cells_covered_twice(keys) == sum(1 for n in cover.values() if n > 1)


# --- the protocol under a bad network ------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_protocol_holds_under_a_bad_network(seed):
    sim, s = simulate(uavs=50, ticks=200, seed=seed)
    assert s.failures() == [], (s.lines(), sim.incidents)
    assert s.server_violations == 0 and s.conflicts_total == 0
    # the run met what it is about: late, duplicated and reordered leases, stalls, stale UAVs
    assert s.offers[Offer.REFUSED] > 0 and s.offers[Offer.SAME] > 0 and s.offers[Offer.OLDER] > 0
    assert s.stalls > 0 and s.contingency_leases > 0 and s.link["lease lost"] > 0
    assert s.refused_reports[(True, "t")] > 0  # reordered reports: the server keeps the newest
    assert s.arrivals >= 5, s.lines()  # 12–23 over seeds 0–9


def test_the_protocol_holds_for_1000_uavs_over_600_ticks():
    sim, s = simulate(uavs=1000, ticks=600, seed=1)
    assert s.failures() == [], (s.lines(), sim.incidents)
    assert s.server_violations == 0 and s.conflicts_total == 0
    assert s.arrivals >= 500, s.lines()  # 1,854–1,933 on seeds 1–2


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    loss=st.floats(0.0, 0.3),
    delay=st.floats(0.0, 3.0),
    jitter=st.floats(0.0, 1.5),
    duplicate=st.floats(0.0, 0.3),
    stall_rate=st.floats(0.0, 0.05),
)
def test_the_protocol_holds_on_any_link(seed, loss, delay, jitter, duplicate, stall_rate):
    link = Link(max_delay_ticks=delay, jitter_ticks=jitter, loss=loss, duplicate=duplicate)
    sim, s = simulate(uavs=12, ticks=40, seed=seed, up=link, down=link, stall_rate=stall_rate)
    assert s.failures() == [], (s.lines(), sim.incidents)


# --- one corner case at a time ---------------------------------------------------------------------


def test_a_lease_delayed_past_its_validity_is_never_flown_and_comes_again():
    k = moving_tick(8)
    # tick k's lease arrives 2.1 periods late (it lapsed at k + 2), tick k+1's is lost
    sim = scripted(Script(leases={(0, k): (2.1,), (0, k + 1): (), (0, k + 2): (0.5,)}), k + 6)
    version = issues(sim)[k][0]
    assert [issues(sim)[j] for j in (k, k + 1, k + 2)] == [(version, "normal")] * 3  # issued again
    t0 = sim.times[0]
    late = [(round((t - t0) / sim.period, 2), o) for t, v, _, o in offers(sim) if v == version]
    assert late == [(k + 2.1, Offer.REFUSED), (k + 2.5, Offer.ADOPTED)]


def test_a_duplicate_lease_changes_nothing():
    k = moving_tick(8)
    sim = scripted(Script(leases={(0, k): (0.1, 0.3)}), k + 4)
    version = issues(sim)[k][0]
    assert [o for _, v, _, o in offers(sim) if v == version] == [Offer.ADOPTED, Offer.SAME]


def test_an_older_lease_that_comes_after_a_newer_one_is_ignored():
    k = moving_tick(8)
    sim = scripted(Script(leases={(0, k): (0.0, 2.5)}), k + 5)
    version = issues(sim)[k][0]
    assert [o for _, v, _, o in offers(sim) if v == version] == [Offer.ADOPTED, Offer.OLDER]
    assert issues(sim)[k + 2][0] > version  # it had flown on


def test_a_client_stalled_for_10_ticks_goes_stale_and_recovers_without_a_violation():
    k = moving_tick(8)
    sim = scripted(Script(stalls=[(0, k + 0.5, 10.0)]), k + 20)
    issued, t0 = issues(sim), sim.times[0]
    assert {issued[j][1] for j in range(k + 4, k + 11)} == {"contingency"}  # silent: stale
    assert issued[k + 12][1] == "normal"  # it reported again
    wake = k + 10.5
    at_wake = [(v, kind, o) for t, v, kind, o in offers(sim) if round((t - t0) / sim.period, 2) == wake]
    # what queued up is past its validity but the last contingency volume, which it is inside
    assert at_wake and all(o != Offer.ADOPTED for _, kind, o in at_wake if kind == "normal")
    later = [(v, o) for t, v, kind, o in offers(sim) if (t - t0) / sim.period > wake + 1 and kind == "normal"]
    assert len({v for v, o in later if o == Offer.ADOPTED}) >= 5  # flying again


def test_a_client_that_flies_a_contingency_lease_stays_inside_its_reservation():
    """Client 0's reports of ticks k..k+3 are lost but one (k+2, sent holding at the far cell F of
    its lease L) comes 2 ticks late; it stalls at k+4.3 for 5 ticks. Stale at k+3, it gets a
    contingency volume with target F, issued again at k+4 (the engine once gave that one the cell
    of its last report as target, so the client flew back there); at k+5 the late report names L,
    older than the contingency, which the client may be flying by then: whatever the engine
    issues, the client holds inside a lease that keeps the others out."""
    k = moving_tick(8)
    script = Script(
        reports={(0, k): (), (0, k + 1): (), (0, k + 2): (2.0,), (0, k + 3): ()}, stalls=[(0, k + 4.3, 5.0)]
    )
    sim = scripted(script, k + 14)
    assert {kind for v, kind in issues(sim).values()} >= {"contingency", "normal"}


# --- a client that breaks the rule is caught ----------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_a_rogue_client_is_caught_by_the_servers_violation_count(seed):
    """Client 0 flies every lease it gets, newer or older, late or not, inside it or not: the
    server counts its reports outside; the compliant clients keep theirs at 0."""
    reordering = Link(jitter_ticks=1.0)  # older leases come often
    sim, s = simulate(uavs=50, ticks=200, seed=seed, rogues=1, down=reordering)
    assert sim.violations(0) > 0 and s.rogue_reports_outside > 0
    assert s.rogue_violations == s.server_violations == sim.violations(0)
    assert all(sim.violations(i) == 0 for i in range(1, 50))
    assert s.failures() == [], (s.lines(), sim.incidents)


def test_the_cli_prints_the_summary():
    from typer.testing import CliRunner

    from pharos.cli import app

    out = CliRunner().invoke(app, ["sim", "protocol", "--uavs", "20", "--ticks", "30", "--seed", "1"])
    assert out.exit_code == 0, out.output
    assert "protocol held" in out.output and "lease latency p50" in out.output
