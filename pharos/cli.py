"""`pharos` console script (typer). Each package adds its own subcommands here."""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")  # benchmarks and the tick run on one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

if sys.argv[1:2] == ["serve"] and not {"--help", "--no-supervise"} & set(sys.argv):
    from service.supervisor import prefork

    prefork()  # its first worker imports the service while this process loads the CLI and the options

from pathlib import Path  # noqa: E402

import typer  # noqa: E402

from pharos.maps import map_app  # noqa: E402  (osmium itself is imported only to import a map)
from pharos.scenario import scenario_app  # noqa: E402

app = typer.Typer(help="Pharos: airspace coordination for UAV fleets.", no_args_is_help=True)
bench = typer.Typer(help="Benchmarks that print numbers.", no_args_is_help=True)
app.add_typer(bench, name="bench")
app.add_typer(map_app, name="map", help="Real urban maps: OpenStreetMap import.")
app.add_typer(scenario_app, name="scenario")


@bench.command("core")
def bench_core(
    envs: int = typer.Option(256, help="E: environments stepped together"),
    uavs: int = typer.Option(10, help="N: UAVs per environment"),
    steps: int = typer.Option(400, help="environment steps to time"),
    ticks: int = typer.Option(200, help="decision ticks to time per fleet size"),
    seed: int = typer.Option(0),
) -> None:
    """Environment throughput and the per-tick decision path (observe + shield)."""
    from airspace.bench import run_core_benchmark

    run_core_benchmark(envs=envs, uavs=uavs, steps=steps, ticks=ticks, seed=seed)


@bench.command("map")
def bench_map(
    path: str = typer.Option("maps/helsinki-district.json", "--map", help="map file"),
    city: str = typer.Option("", help="a generated street-grid city instead: x,y,z metres (1 m cells)"),
    seed: int = typer.Option(0),
) -> None:
    """What one world costs: seconds to load, bytes of its grids, resident memory."""
    from airspace.bench import run_map_benchmark

    size = tuple(int(v) for v in city.split(",")) if city else None
    run_map_benchmark(None if size else path, size, seed)


@bench.command("decision")
def bench_decision(
    model: str = typer.Option("models/pharos-mappo.onnx", help="ONNX policy with its model card"),
    ticks: int = typer.Option(200, help="ticks to time per fleet size"),
    seed: int = typer.Option(900001, help="paper scenario seed (held out from training)"),
) -> None:
    """The service's decision path with the shipped policy: observe + ONNX (+ fear-aware routes) + shield,
    10/20/30/100 UAVs."""
    from evaluation.bench import run_decision_benchmark

    run_decision_benchmark(model, ticks, seed)


@bench.command("tick")
def bench_tick(
    uavs: int = typer.Option(1000, help="UAVs flying"),
    ticks: int = typer.Option(150, help="ticks per case"),
    box: str = typer.Option("-70,-60,0,0,0,34", help="the constraint's ENU box: min x,y,z,max x,y,z"),
    map: str = typer.Option("maps/helsinki-block.json"),
    model: str = typer.Option("models/pharos-mappo.onnx"),
    seed: int = typer.Option(0),
) -> None:
    """The engine's tick in-process: plain, with an operator's constraint, and with an emergency."""
    from service.tick_bench import run_tick_benchmark

    run_tick_benchmark(map, model, uavs, ticks, [float(v) for v in box.split(",")], seed)


@bench.command("start")
def bench_start(
    runs: int = typer.Option(10, help="cold starts of `pharos serve`"),
    restarts: int = typer.Option(3, help="kill -9 of the worker after each cold start"),
    importtime: bool = typer.Option(True, help="one more start under python -X importtime"),
) -> None:
    """Cold start (exec of `pharos serve` → /readyz ready) and kill -9 of its worker → ready:
    median and max, each step's time, the CPU used and the imports."""
    from loadgen.start_bench import run_start_benchmark

    run_start_benchmark(runs, restarts, importtime)


@bench.command("service")
def bench_service(
    uavs: str = typer.Option("100,1000", help="comma-separated fleet sizes"),
    seconds: float = typer.Option(20.0, help="steady 10 Hz phase per size"),
    flood_seconds: float = typer.Option(5.0, help="flat-out telemetry phase per size"),
    procs: int = typer.Option(1, help="client processes (load generator)"),
    tick_ms: float = typer.Option(100.0, help="server tick period"),
    redis_url: str | None = typer.Option(None, help="benchmark the Redis store instead of memory"),
) -> None:
    """N WebSocket UAV clients on loopback: ingest rate, tick p50/p99, lease delivery p50/p99."""
    from loadgen.service_bench import run_service_benchmark

    sizes = [int(x) for x in uavs.split(",") if x.strip()]
    run_service_benchmark(sizes, seconds, flood_seconds, procs, tick_ms, redis_url)


@bench.command("failover")
def bench_failover(
    nodes: int = typer.Option(3, help="zone-node instances"),
    uavs: int = typer.Option(60, help="UAVs flying"),
    seconds: float = typer.Option(15.0, help="how long the fleet flies after every UAV has a lease"),
    fault_at: float = typer.Option(5.0, help="when the owner of the most zones is killed (or paused)"),
    fault: str = typer.Option("kill", help="kill (SIGKILL) or pause (SIGSTOP for --pause-s, then SIGCONT)"),
    pause_s: float = typer.Option(2.0, help="how long a paused owner stays stopped"),
    cluster: bool = typer.Option(False, help="on a local 3-master Redis Cluster instead of one Redis"),
    ttl_ms: int = typer.Option(500, help="zone ownership TTL (the failover time)"),
    zone_size: float = typer.Option(40.0, help="zone edge in metres"),
    seed: int = typer.Option(1, help="starts and destinations"),
) -> None:
    """Zone-node instances on their own Redis (or Cluster) and a fleet; one instance fails:
    takeover time, overlapping leases, UAVs lost, leases missed per UAV, the zones' lease logs."""
    from loadgen.failover_bench import run_failover_benchmark

    report = run_failover_benchmark(
        nodes=nodes, uavs=uavs, seconds=seconds, fault_at=fault_at, fault=fault, pause_s=pause_s,
        cluster=cluster, ttl_ms=ttl_ms, zone_size=zone_size, seed=seed, echo=typer.echo,
    )  # fmt: skip
    if report.failures():
        raise typer.Exit(1)


@bench.command("zoned-serve")
def bench_zoned_serve(
    instances: int = typer.Option(2, help="pharos serve --zone-size instances"),
    uavs: int = typer.Option(20, help="UAVs, each on a WebSocket to one of them (round robin)"),
    seconds: float = typer.Option(12.0, help="how long the fleet flies"),
    kill_at: float = typer.Option(
        -1.0, help="kill -9 the last instance this many seconds in (negative: never)"
    ),
    ttl_ms: int = typer.Option(1000, help="zone ownership TTL (the failover time)"),
    zone_size: float = typer.Option(40.0, help="zone edge in metres"),
    seed: int = typer.Option(1, help="starts and destinations"),
    city: str = typer.Option("", help="on a generated street-grid city of x,y,z metres (e.g. 2000,2000,120)"),
    cluster: bool = typer.Option(False, help="on a local 3-master Redis Cluster instead of one Redis"),
) -> None:
    """Zoned pharos serve instances, UAVs on sockets to any of them, an operator: lease delivery
    by whether the socket is on the zone's owner, takeover after a kill, overlaps, lost UAVs."""
    import asyncio
    import signal
    import sys

    from loadgen.zoned_serve import run_zoned_serve

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # (so its instances and Redis are stopped)

    run = run_zoned_serve(
        instances=instances, uavs=uavs, seconds=seconds, kill_at=kill_at if kill_at >= 0 else None,
        ttl_ms=ttl_ms, zone_size=zone_size, seed=seed, echo=typer.echo,
        city=tuple(int(v) for v in city.split(",")) if city else None, cluster=cluster,
    )  # fmt: skip
    report = asyncio.run(run)
    if report.failures():
        raise typer.Exit(1)


@bench.command("cluster")
def bench_cluster(
    runs: str = typer.Option(
        "", help="instances:uavs:zone_m,... (default: a sweep of UAVs, zone sizes and instances)"
    ),
    seconds: float = typer.Option(10.0, help="flying time per run"),
    cluster: bool = typer.Option(False, help="on a local 3-master Redis Cluster instead of one Redis"),
    seed: int = typer.Option(1, help="starts and destinations"),
    plot: Path | None = typer.Option(None, help="draw the sweep here (PNG, with a CSV beside it)"),  # noqa: B008
) -> None:
    """Zone-node instances × zones × UAVs crossing the map: per instance tick p50/p99, handoffs per
    second, lease delivery latency, overlaps."""
    from loadgen.cluster_bench import DEFAULT_RUNS, run_cluster_benchmark

    parsed = [tuple(t(v) for t, v in zip((int, int, float), r.split(":"), strict=True))
              for r in runs.split(",") if r.strip()] or DEFAULT_RUNS  # fmt: skip
    rows = run_cluster_benchmark(parsed, seconds, cluster, seed, plot, typer.echo)
    if any(r.overlaps for r in rows):
        raise typer.Exit(1)


@app.command("zone-node")
def zone_node(
    redis_url: str = typer.Option(..., help="redis://host:port/db of a Redis or of a Cluster node"),
    instance: str = typer.Option(..., help="this instance's name in the store"),
    zone_size: float = typer.Option(40.0, help="zone edge in metres (every instance the same)"),
    ttl_ms: int = typer.Option(500, help="zone ownership TTL: the failover time"),
    share: int | None = typer.Option(None, help="zones to hold at most (default: a fair share)"),
    prefix: str = typer.Option("pharos:", help="key prefix in Redis"),
    map: Path = typer.Option(Path("maps/helsinki-block.json"), help="pharos.map/1 file"),  # noqa: B008
    model: Path = typer.Option(Path("models/pharos-mappo.onnx"), help="ONNX policy"),  # noqa: B008
    tick_ms: float = typer.Option(100.0, help="tick period (every instance the same)"),
) -> None:
    """One instance ticking its share of a zoned airspace on Redis, no HTTP: UAV messages come
    through the zones' inboxes, leases go out on <prefix>leases (see service/zone_node.py)."""
    from service.zone_node import run_node

    run_node(redis_url, instance, map_path=map, model=model, zone_size=zone_size, ttl_ms=ttl_ms,
             share=share, prefix=prefix, tick_ms=tick_ms, echo=typer.echo)  # fmt: skip


sim = typer.Typer(
    help="Deterministic simulations in simulated time that print numbers.", no_args_is_help=True
)
app.add_typer(sim, name="sim")


@sim.command("protocol")
def sim_protocol(
    uavs: int = typer.Option(1000, help="N: UAVs, one protocol client each"),
    ticks: int = typer.Option(600, help="ticks to simulate"),
    seed: int = typer.Option(1, help="drives placement, destinations, the link and the stalls"),
    loss: float = typer.Option(0.05, help="probability that a message is lost, each way"),
    max_delay_ticks: float = typer.Option(3.0, help="longest delay of a message, in tick periods"),
    duplicate: float = typer.Option(0.02, help="probability that a message comes twice"),
    stall_rate: float = typer.Option(0.003, help="per client and tick: probability that it stalls"),
    max_stall_ticks: float = typer.Option(10.0, help="longest stall, in tick periods"),
    rogues: int = typer.Option(0, help="clients that break the client rule (flagged by the server)"),
    map: str = typer.Option("maps/helsinki-block.json", help="pharos.map/1 file"),
    model: str = typer.Option("models/pharos-mappo.onnx", help="ONNX policy with its model card"),
) -> None:
    """The lease protocol under a bad network: the real engine and N clients, no wall clock."""
    from service.netsim import Link, SimConfig, main

    link = Link(max_delay_ticks=max_delay_ticks, loss=loss, duplicate=duplicate)
    config = SimConfig(
        uavs=uavs, ticks=ticks, seed=seed, up=link, down=link, stall_rate=stall_rate,
        max_stall_ticks=max_stall_ticks, rogues=rogues,
    )  # fmt: skip
    if main(config, map, model, typer.echo).failures():
        raise typer.Exit(1)


@app.command("chaos")
def chaos(
    uavs: int = typer.Option(200, help="UAVs flying while the faults are injected"),
    fault_seconds: float = typer.Option(
        10.0, help="how long Redis is away (killed, frozen) or read flat out"
    ),
    restarts: int = typer.Option(3, help="kills in a row, of the worker (worker-crash) and of the server"),
    faults: str = typer.Option(
        "redis-kill,redis-freeze,worker-crash,server-restart,heavy-reads,operator-sockets,idle-connections",
        help="comma-separated, run in this order",
    ),
    tick_ms: float = typer.Option(100.0, help="server tick period"),
    seed: int = typer.Option(0, help="starts and destinations"),
    json_out: Path | None = typer.Option(  # noqa: B008
        None, "--json", help="also write the rows (with the log lines) here"
    ),
) -> None:
    """Faults injected into a running airspace (its own redis-server and `pharos serve` on
    loopback, a fleet in this process): leases delivered during each, p99 delivery, overlaps,
    violations, UAVs lost, recovery time, the worst tick gap and the server's log lines."""
    from loadgen.chaos import run_chaos

    wanted = [f.strip() for f in faults.split(",") if f.strip()]
    try:
        run_chaos(uavs, fault_seconds, restarts, wanted, tick_ms, seed, json_out)
    except (ValueError, RuntimeError) as e:
        typer.echo(f"pharos chaos: {e}", err=True)
        raise typer.Exit(2) from None


from policy_export.cli import register as register_training  # noqa: E402  (torch loads lazily)

register_training(app, bench)  # train, export, experiments; bench train

from evaluation.cli import evaluate_app  # noqa: E402  (heavy imports happen inside the commands)

app.add_typer(
    evaluate_app,
    name="evaluate",
    help="Evaluate controllers: one scenario, `paper` (Table 2), `scale`.",
    no_args_is_help=True,  # (its own options run one scenario: with none, its help, not an error)
)

from service.cli import register as register_service  # noqa: E402  (FastAPI loads lazily)

register_service(app)  # serve, openapi

from clients.cli import register as register_clients  # noqa: E402
from clients.mavlink.cli import register as register_mavlink  # noqa: E402

register_clients(app)  # fleet, pedestrians
register_mavlink(app)  # sim-vehicle, bridge

if __name__ == "__main__":
    app()
