"""Service settings: one pydantic-settings model, read from ``PHAROS_*`` environment variables and
overridden by ``pharos serve`` options."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from airspace.route import ROUTE_CELL_LIMIT, RouteSettings

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MAP = ROOT / "maps" / "helsinki-block.json"
DEFAULT_MODEL = ROOT / "models" / "pharos-mappo.onnx"


class Settings(BaseSettings):
    """Everything ``pharos serve`` can be told; each field is also ``PHAROS_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="PHAROS_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    map: Path = Field(DEFAULT_MAP, description="pharos.map/1 or pharos.scenario/1 file of the airspace")
    model: Path = Field(DEFAULT_MODEL, description="exported ONNX actor; its .card.json must sit next to it")
    redis_url: str | None = Field(None, description="redis://host:port/db; unset = the in-process store")
    redis_prefix: str = Field("pharos:", description="key prefix of everything Pharos keeps in Redis")
    redis_commit_timeout: float = Field(
        1.0,
        gt=0,
        le=30,
        description="seconds a commit to Redis may take before it counts as failed (it is kept and sent "
        "again; a tick waits for its commit at most half a period)",
    )
    instance_id: str | None = Field(
        None,
        max_length=200,
        description="this instance's name in the store's leader key; unset = host name and port. A "
        "restarted instance takes its own key over at once (a new fencing epoch: a predecessor still "
        "alive is fenced off); another instance waits until the key lapses",
    )
    zone_size: float | None = Field(
        None,
        gt=0,
        description="zone edge in metres: the airspace is shared by every pharos serve on the same Redis "
        "(--redis-url) with the same map, zone size and tick, each ticking a fair share of the zones "
        "and serving any UAV and operator; unset = this instance ticks the whole map",
    )
    zone_ttl_ms: int = Field(
        500,
        ge=100,
        le=60_000,
        description="how long a zone stays an instance's without a commit: the failover time (another "
        "instance takes the zone this long after the owner's last tick), and the longest store blip an "
        "owner rides out without losing its zones",
    )
    supervise: bool = Field(
        True,
        description="run the airspace in a worker process that a supervisor replaces at once when it dies "
        "(it keeps the imports, the map's grids and the listening socket; POSIX only)",
    )
    lease_log_max: int = Field(
        1200,
        ge=1,
        description="ticks of the audit lease log kept (an entry per tick: 2 min at 10 Hz; ~250 B a lease)",
    )

    telemetry_persist_ticks: int = Field(
        10, ge=1, le=10_000, description="latest telemetry goes to the store every this many ticks"
    )
    tick_ms: float = Field(100.0, gt=0, le=10_000, description="tick period; SPEC's Δt is one tick")
    lease_ticks: int = Field(2, ge=1, le=100, description="a lease is valid for this many tick periods")
    stale_ticks: int = Field(3, ge=1, le=1000, description="ticks without telemetry before a UAV is stale")
    release_after: float = Field(
        120.0,
        ge=0,
        description="seconds without telemetry (or, never having reported, since registration) after "
        "which a UAV's space is freed: it stays registered and starts again with its next report; 0 = never",
    )
    contingency_margin: float = Field(
        2.0, ge=0, le=50, description="metres a stale UAV's contingency volume grows around its last lease"
    )
    max_speed: float = Field(20.0, gt=0, description="telemetry speeds above this (m/s) are refused")
    pedestrian_ttl_max: float = Field(60.0, gt=0, description="longest TTL (s) a feed may give a pedestrian")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="larger request bodies get 413")
    max_uavs: int = Field(10_000, ge=1)
    max_pedestrians: int = Field(20_000, ge=0)
    intra_op_threads: int = Field(1, ge=1, description="onnxruntime intra-op threads for the policy")
    route_fear: float = Field(
        RouteSettings.fear,
        ge=0,
        le=1000,
        description="fear-aware routes: a move costs a cell plus this times the fear it causes (Eq. 2), and "
        "the policy's preferences are ranked under each UAV's cheapest way to its destination; 0 = the "
        f"policy alone. Maps of over {ROUTE_CELL_LIMIT:,} free cells get no routes (the default Helsinki "
        "block has 458,718)",
    )
    route_sharpness: float = Field(
        RouteSettings.sharpness, gt=0, le=100, description="how strongly a cheaper route outranks the policy"
    )
    route_temper: float = Field(
        RouteSettings.temper,
        ge=0,
        le=1,
        description="exponent on the policy's probabilities under the route (below 1 it breaks near-ties; "
        "0: the routes alone)",
    )
    route_max_age: int = Field(
        RouteSettings.max_age,
        ge=1,
        le=100,
        description="ticks a destination's route field is kept (ticks with a UAV on a mission)",
    )
    route_rebuild_limit: int = Field(
        RouteSettings.rebuild_limit,
        ge=1,
        le=10_000,
        description="old route fields rebuilt per tick at most, the oldest first (bounds a tick's cost)",
    )

    replay: list[Path] = Field(
        default_factory=list, description="pharos.trajectory/1 files the dashboard can replay by URL"
    )
    admin_token: str | None = Field(None, description="bootstrap admin token (kept only as a hash)")
    admin_token_file: Path = Field(
        Path(".pharos/admin-token"),
        description="where a generated admin token is written (mode 0600) when none is given",
    )
    insecure_no_auth: bool = Field(False, description="development only: every request is admin")
    log_level: str = "info"
    gc_threshold: tuple[int, int, int] = Field(
        (50_000, 50, 1000), description="gc.set_threshold for the service process (latency over memory)"
    )
    ws: str = Field("websockets-sansio", description="uvicorn's WebSocket implementation")
    request_timeout: float = Field(
        10.0,
        gt=0,
        le=600,
        description="seconds a connection has to send a whole request (from connecting, or from the first "
        "byte of the next request on a keep-alive connection); then it is closed",
    )
    idle_timeout: float = Field(
        5.0, gt=0, le=3600, description="seconds an HTTP keep-alive connection may wait for its next request"
    )
    ws_ping_interval: float = Field(
        20.0,
        gt=0,
        le=3600,
        description="seconds between the server's pings on a WebSocket; a peer that leaves one unanswered "
        "this long is closed (1011)",
    )
    max_connections_per_ip: int = Field(
        4096,
        ge=0,
        description="connections open at once from one remote address; more are refused with 429 "
        "(0 = no cap)",
    )

    @property
    def route(self) -> RouteSettings:
        """The ``route_*`` settings as the engine takes them."""
        return RouteSettings(
            self.route_fear,
            self.route_sharpness,
            self.route_temper,
            self.route_max_age,
            self.route_rebuild_limit,
        )
