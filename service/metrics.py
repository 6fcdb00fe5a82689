"""Prometheus exposition of the service's counters (read at scrape time, nothing on the hot path)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector


class ServiceCollector(Collector):
    def __init__(self, service) -> None:
        self.service = service

    def collect(self):
        svc = self.service
        e = svc.engine
        m = svc.ticker.metrics()
        uav_sockets, operator_sockets = svc.sockets.count()

        def counter(name: str, doc: str, value: float):
            c = CounterMetricFamily(name, doc)
            c.add_metric([], value)
            return c

        def gauge(name: str, doc: str, value: float):
            g = GaugeMetricFamily(name, doc)
            g.add_metric([], value)
            return g

        yield counter("pharos_ticks", "Ticks run", e.tick)
        yield counter("pharos_ticks_overrun", "Ticks that took longer than their period", m["ticks_overrun"])
        yield counter("pharos_ticks_late", "Ticks that started more than a period late", m["ticks_late"])
        yield counter("pharos_telemetry", "Telemetry reports accepted", e.telemetry_total)
        yield counter("pharos_telemetry_rejected", "Telemetry reports refused", e.telemetry_rejected)
        yield counter(
            "pharos_lease_conflicts", "Cells covered by two leases, summed over ticks", e.conflicts_total
        )
        yield counter(
            "pharos_lease_violations", "Telemetry reports outside the UAV's own lease", e.violations_total
        )
        yield counter("pharos_arrivals", "UAVs that reached their destination", e.arrivals_total)
        yield gauge(
            "pharos_store_reachable", "1 while the store's commits go through", float(m["store_reachable"])
        )
        yield counter("pharos_store_outages", "Times the store stopped answering", m["store_outages_total"])
        yield gauge(
            "pharos_store_queued_ticks", "Ticks issued, not yet in the store", m["store_queued_ticks"]
        )
        yield counter(
            "pharos_ticks_held", "Ticks that issued nothing: the store away too long", m["ticks_held"]
        )
        yield counter(
            "pharos_commits_not_durable",
            "Ticks whose leases went out before durable",
            m["commits_not_durable"],
        )
        g = GaugeMetricFamily("pharos_uavs", "Registered UAVs by state", labels=["state"])
        for state, n in m["by_state"].items():
            g.add_metric([state], n)
        yield g
        yield gauge("pharos_humans", "Live pedestrians", m["humans"])
        yield gauge("pharos_human_fear", "h.f. of the last tick (paper units)", m["human_fear"])
        yield gauge("pharos_spatial_entropy", "Spatial entropy over the window (raw)", m["spatial_entropy"])
        yield gauge("pharos_tick_ms", "Duration of the last tick (ms)", m["tick_ms"])
        yield gauge("pharos_tick_ms_p99", "p99 tick duration over the window (ms)", m["tick_ms_p99"])
        yield gauge("pharos_operator_streams", "Connected operator sockets", operator_sockets)
        yield gauge("pharos_uav_streams", "Connected UAV sockets", uav_sockets)


class ZonedCollector(Collector):
    """A zoned airspace's instance: the airspace's counts (summed over the instances heard), the
    zones with and without an owner, and this instance's own tick and posts."""

    def __init__(self, service) -> None:
        self.service = service

    def collect(self):
        svc = self.service
        m = svc.metrics()
        uav_sockets, operator_sockets = svc.sockets.count()
        z = m["zones"]
        C, G = CounterMetricFamily, GaugeMetricFamily
        for kind, name, doc, value in (
            (C, "pharos_ticks", "Ticks this instance ran", svc.node.ticks),
            (C, "pharos_ticks_overrun", "Ticks of this instance longer than a period", m["ticks_overrun"]),
            (G, "pharos_tick_ms", "Duration of this instance's last tick (ms)", m["tick_ms"]),
            (G, "pharos_tick_ms_p99", "p99 of this instance's ticks, last minute (ms)", m["tick_ms_p99"]),
            (G, "pharos_zones_held", "Zones this instance ticks", len(z["here"])),
            (G, "pharos_instances", "Instances heard in the last 2 s", len(m["instances"])),

            (C, "pharos_inbox_posted", "UAV messages this instance put in zone inboxes", svc.posted_total),
            (C, "pharos_inbox_post_failures", "Batches of UAV messages the store refused", svc.post_failures),
            (C, "pharos_inbox_dropped", "UAV messages dropped: the store away too long", svc.dropped_total),
            (G, "pharos_store_reachable", "1 while the store answers here", float(m["store_reachable"])),
            (G, "pharos_operator_streams", "Connected operator sockets", operator_sockets),
            (G, "pharos_uav_streams", "Connected UAV sockets", uav_sockets),
        ):  # fmt: skip
            family = kind(name, doc)
            family.add_metric([], value)
            yield family
        # (counters per instance: a sum over the instances alive would go down when one dies)
        for name, doc, key in (
            ("pharos_telemetry", "Telemetry reports accepted, per instance heard", "telemetry_total"),
            ("pharos_lease_conflicts", "Cells covered twice, over ticks, per instance", "conflicts_total"),
        ):  # fmt: skip
            c = C(name, doc, labels=["instance"])
            for instance, counts in m["instances"].items():
                c.add_metric([instance], counts.get(key, 0))
            yield c
        g = G("pharos_zones", "Zones of the airspace by whether an instance ticks them", labels=["state"])
        g.add_metric(["owned"], z["count"] - len(z["unowned"]))
        g.add_metric(["unowned"], len(z["unowned"]))
        g.add_metric(["silent"], len(z["silent"]))  # (owned, by an instance not heard for 5 ticks)
        yield g
        g = GaugeMetricFamily("pharos_uavs", "UAVs by state (all instances)", labels=["state"])
        for state, n in m["by_state"].items():
            g.add_metric([state], n)
        yield g


def registry_for(service) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ZonedCollector(service) if service.zoned else ServiceCollector(service))
    return registry
