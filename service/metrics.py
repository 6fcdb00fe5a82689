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


def registry_for(service) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(service))
    return registry
