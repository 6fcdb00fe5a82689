"""The SDK's constraint and audit calls against a real ``pharos serve``, sync and async: create a box
and a polygon, list, get, Volume4D, delete, the audit log, and the errors (409 duplicate, 422 bad
box, 404 unknown, 403 for a UAV token), plus the checks made before sending."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from service_server import Server

from airspace.geodesy import EnuFrame
from airspace.world import GeoOrigin
from clients.sdk import (
    AsyncPharosClient,
    AuditEntry,
    Conflict,
    Constraint,
    Forbidden,
    NotFound,
    PharosClient,
    ValidationFailed,
)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("sdk-constraints")) as s:
        yield s


@pytest.fixture(scope="module")
def world(server):
    with PharosClient(server.url, server.admin_token) as admin:
        view = admin.map()
    return view, EnuFrame(GeoOrigin(view.origin.lat, view.origin.lon, view.origin.alt))


def operator(server) -> tuple[PharosClient, str]:
    with PharosClient(server.url, server.admin_token) as admin:
        token = admin.create_token("operator", name="control room")
    return PharosClient(server.url, token.token), token.id


def box_in(view, x: float, y: float) -> tuple[tuple, tuple]:
    z0 = view.min[2]
    return (x, y, z0), (x + 8.0, y + 6.0, min(z0 + 20.0, view.max[2]))


def test_box_and_polygon_constraints_sync(server, world):
    view, frame = world
    client, token_id = operator(server)
    with client:
        lo, hi = box_in(view, 20.0, 20.0)
        end = datetime.now(UTC) + timedelta(hours=1)
        box = client.create_constraint("sdk-box", box=(lo, hi), end=end, reason="crane lift")
        assert isinstance(box, Constraint) and box.id == "sdk-box" and box.active
        assert box.volume.box is not None and box.volume.box.min == lo and box.volume.box.max == hi
        assert box.volume.polygon is None and box.cells > 0 and box.reason == "crane lift"
        assert box.created_by == token_id and box.start is None
        assert abs((box.end - end).total_seconds()) < 1e-3 and box.created_at.tzinfo is not None
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        np.testing.assert_allclose(box.enu.outline, [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], atol=1e-6)
        assert box.enu.z == pytest.approx((z0, z1))
        corners = frame.to_geodetic([[x, y, z0] for x, y in box.enu.outline])[:, :2]
        np.testing.assert_allclose(box.geo.outline, corners, atol=1e-7)

        enu = [[-40.0, 30.0, 0.0], [-30.0, 30.0, 0.0], [-35.0, 40.0, 0.0]]
        ring = frame.to_geodetic(enu)[:, :2].tolist()
        band = (view.origin.alt + view.max[2] - 9.0, view.origin.alt + view.max[2] - 1.0)  # over the roofs
        later = datetime.now(UTC) + timedelta(hours=2)
        poly = client.create_constraint(
            "sdk-poly",
            polygon=ring,
            altitude=band,
            start=later,
            end=later + timedelta(hours=1),
            reason="event",
        )
        assert poly.volume.polygon is not None and not poly.active  # it starts in two hours
        np.testing.assert_allclose(poly.volume.polygon, ring, atol=1e-9)
        assert poly.volume.altitude == pytest.approx(band) and poly.geo.altitude == pytest.approx(band)
        np.testing.assert_allclose(poly.geo.outline, ring, atol=1e-9)

        listed = {c.id: c for c in client.constraints()}
        assert {"sdk-box", "sdk-poly"} <= set(listed) and listed["sdk-box"] == box
        assert client.constraint("sdk-poly") == poly

        volumes = client.constraint_volume4d("sdk-box")
        assert len(volumes) == 1
        v = volumes[0].volume
        got = [(p.lat, p.lng) for p in v.outline_polygon.vertices]
        np.testing.assert_allclose(got, box.geo.outline, atol=1e-7)
        assert v.altitude_lower.value <= box.geo.altitude[0] < box.geo.altitude[1] <= v.altitude_upper.value
        assert volumes[0].time_end.value.endswith("Z")

        # errors, mapped like every other call's
        with pytest.raises(Conflict):
            client.create_constraint("sdk-box", box=box_in(view, -20.0, -20.0), reason="again")
        with pytest.raises(ValidationFailed) as bad:
            client.create_constraint("sdk-flat", box=((0, 0, z0), (5, 5, z0)), reason="zero volume")
        assert bad.value.status == 422 and any(f.startswith("volume") for f in bad.value.fields), bad.value
        with pytest.raises(ValidationFailed) as bad:
            client.create_constraint(
                "sdk-late", box=box_in(view, -20.0, 20.0), start=later, end=end, reason="r"
            )
        assert any("end" in f or "start" in f for f in bad.value.fields), bad.value
        with pytest.raises(NotFound):
            client.constraint("sdk-none")
        with pytest.raises(NotFound):
            client.delete_constraint("sdk-none")
        with pytest.raises(NotFound):
            client.constraint_volume4d("sdk-none")
        assert "sdk-flat" not in {c.id for c in client.constraints()}  # nothing stored

        # the audit log names who did it, newest first
        entries = client.audit(10)
        assert all(isinstance(e, AuditEntry) for e in entries)
        mine = [(e.action, e.target) for e in entries if e.by == token_id]
        assert mine[:2] == [("constraint.create", "sdk-poly"), ("constraint.create", "sdk-box")]
        assert entries == sorted(entries, key=lambda e: e.at, reverse=True)

        gone = client.delete_constraint("sdk-box")
        assert gone is not None and gone.id == "sdk-box" and gone.reason == "crane lift"
        with pytest.raises(NotFound):
            client.constraint("sdk-box")
        assert "sdk-box" not in {c.id for c in client.constraints()}
        first = client.audit(1)
        assert len(first) == 1 and (first[0].action, first[0].target, first[0].by) == (
            "constraint.delete", "sdk-box", token_id
        )  # fmt: skip
        client.delete_constraint("sdk-poly")

        # a UAV's token reads them, but does not change them or read the audit log
        with PharosClient(server.url, server.admin_token) as admin:
            reg = admin.register_uav("sdk-c-1", position=(0.0, 0.0, view.min[2] + 10.5))
            with admin.with_token(reg.token) as uav:
                assert isinstance(uav.constraints(), list)
                with pytest.raises(Forbidden):
                    uav.create_constraint("sdk-uav", box=box_in(view, 20.0, -20.0), reason="no")
                with pytest.raises(Forbidden):
                    uav.audit()
            admin.deregister_uav("sdk-c-1")


def test_constraints_async(server, world):
    view, frame = world

    async def main() -> None:
        async with AsyncPharosClient(server.url, server.admin_token) as client:
            lo, hi = box_in(view, -30.0, -30.0)
            made = await client.create_constraint("sdk-async", box={"min": lo, "max": hi}, reason="async")
            assert made.active and made.volume.box.max == hi
            admin_id = made.created_by  # (the contract says "admin"; the server may name its admin token)
            assert admin_id in ("admin", "bootstrap")
            assert "sdk-async" in [c.id for c in await client.constraints()]
            assert await client.constraint("sdk-async") == made
            assert len(await client.constraint_volume4d("sdk-async")) == 1
            with pytest.raises(Conflict):
                await client.create_constraint("sdk-async", box=(lo, hi), reason="twice")
            with pytest.raises(ValidationFailed):
                await client.create_constraint("sdk-async-2", box=(hi, lo), reason="min above max")
            entries = await client.audit(5)
            assert (entries[0].action, entries[0].target, entries[0].by) == (
                "constraint.create", "sdk-async", admin_id
            )  # fmt: skip
            assert (await client.delete_constraint("sdk-async")).id == "sdk-async"
            with pytest.raises(NotFound):
                await client.constraint("sdk-async")
            assert (await client.audit(1))[0].action == "constraint.delete"

    asyncio.run(main())


def test_bad_calls_are_refused_before_sending():
    client = PharosClient("http://127.0.0.1:9", "token")  # (nothing listens: nothing may be sent)
    box = ((0, 0, 0), (1, 1, 1))
    cases = [
        dict(reason="neither"),
        dict(box=box, polygon=[(60, 24), (60.1, 24), (60, 24.1)], altitude=(0, 9), reason="both"),
        dict(polygon=[(60, 24), (60.1, 24), (60, 24.1)], reason="no altitude"),
        dict(box=box, altitude=(0, 9), reason="altitude with a box"),
        dict(box=((0, 0), (1, 1)), reason="2-D box"),
        dict(box=((0, 0, float("nan")), (1, 1, 1)), reason="NaN"),
        dict(box=box, start=datetime(2030, 1, 1), reason="naive datetime"),
    ]
    for kwargs in cases:
        with pytest.raises(ValueError):
            client.create_constraint("c", **kwargs)
    client.close()
