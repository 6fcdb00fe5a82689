"""The deployment files (Dockerfile, .dockerignore, docker-compose.yml) checked against the code they
deploy: settings names, ports, the Redis URL, the shipped map and model, the extras the image installs.

No Docker engine is needed: the files are parsed here (the Dockerfile line by line, compose as YAML).
"""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import SplitResult, urlsplit

import pytest
import yaml
from typer.main import get_command

from airspace.policy import card_path
from pharos.cli import app as cli
from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
APP = PurePosixPath("/app")  # where the Dockerfile puts the build context
REDIS_DEFAULT_PORT = 6379
PREFIX = Settings.model_config["env_prefix"]
# ${NAME}, ${NAME:-default}, ${NAME-default}, ${NAME:?message}, ${NAME?message}
INTERPOLATION = re.compile(r"\$\{(?P<name>\w+)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}")


# --- Dockerfile ------------------------------------------------------------------------------------


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` per instruction: comments and blank lines dropped, backslash
    continuations joined (comment lines inside a continuation are dropped, as Docker does)."""
    instructions: list[tuple[str, str]] = []
    pending = ""
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        keyword, _, arguments = (pending + stripped).partition(" ")
        instructions.append((keyword.upper(), arguments.strip()))
        pending = ""
    assert not pending, "the Dockerfile ends inside a backslash continuation"
    return instructions


def exec_form(arguments: str) -> list[str]:
    """The argv of an exec-form (JSON array) CMD/ENTRYPOINT/HEALTHCHECK CMD; shell form fails."""
    assert arguments.startswith("["), f"shell form {arguments!r}: signals would go to /bin/sh, not pharos"
    argv = json.loads(arguments)
    assert isinstance(argv, list) and all(isinstance(a, str) for a in argv)
    return argv


def env_pairs(arguments: str) -> dict[str, str]:
    """``ENV K=V K2=V2`` or the legacy ``ENV K V``."""
    tokens = shlex.split(arguments)
    if "=" not in tokens[0]:
        return {tokens[0]: " ".join(tokens[1:])}
    return dict(token.split("=", 1) for token in tokens)


class Dockerfile:
    def __init__(self, text: str):
        self.instructions = dockerfile_instructions(text)

    def all(self, keyword: str) -> list[str]:
        return [arguments for kw, arguments in self.instructions if kw == keyword]

    def last(self, keyword: str) -> str | None:
        found = self.all(keyword)
        return found[-1] if found else None

    @property
    def cmd(self) -> list[str]:
        cmd = self.last("CMD")
        assert cmd is not None, "the Dockerfile has no CMD"
        return exec_form(cmd)

    @property
    def env(self) -> dict[str, str]:
        env: dict[str, str] = {}
        for arguments in self.all("ENV"):
            env |= env_pairs(arguments)
        return env

    @property
    def healthcheck(self) -> list[str] | None:
        """The HEALTHCHECK's argv; None for none or ``HEALTHCHECK NONE``."""
        arguments = self.last("HEALTHCHECK")
        if arguments is None or arguments.upper() == "NONE":
            return None
        match = re.fullmatch(r"(?:--\S+\s+)*CMD\s+(.*)", arguments, re.DOTALL)
        assert match, f"unreadable HEALTHCHECK {arguments!r}"
        return exec_form(match.group(1))

    @property
    def exposed_ports(self) -> set[int]:
        return {int(port.split("/")[0]) for arguments in self.all("EXPOSE") for port in arguments.split()}

    @property
    def pip_installs(self) -> list[str]:
        return [a for a in self.all("RUN") if re.search(r"\bpip\d?(\.\d+)?\s+install\b", a)]

    @property
    def extras(self) -> set[str]:
        """The extras of the project (the build context in /app) that ``pip install`` installs."""
        extras: set[str] = set()
        for arguments in self.pip_installs:
            for spec in re.findall(rf"{APP}/?\[([^\]]*)\]", arguments):
                extras |= {e.strip() for e in spec.split(",")}
        return extras

    def copies(self) -> list[tuple[list[str], PurePosixPath]]:
        """``(sources, absolute destination)`` of each COPY, relative destinations resolved against the
        WORKDIR in force."""
        workdir, copies = PurePosixPath("/"), []
        for keyword, arguments in self.instructions:
            if keyword == "WORKDIR":
                workdir = workdir / arguments
            elif keyword == "COPY":
                tokens = [t for t in shlex.split(arguments) if not t.startswith("--")]
                copies.append((tokens[:-1], workdir / tokens[-1]))
        return copies


@pytest.fixture(scope="module")
def dockerfile() -> Dockerfile:
    return Dockerfile((ROOT / "Dockerfile").read_text())


# --- .dockerignore ---------------------------------------------------------------------------------


def _ignore_regex(pattern: str) -> re.Pattern[str]:
    """Docker's .dockerignore match (Go filepath.Match plus ``**``); a match on a directory also
    excludes everything under it."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        elif pattern[i] == "[":
            end = pattern.index("]", i + 2)
            body = pattern[i + 1 : end]
            out, i = out + "[" + ("^" + body[1:] if body[0] in "!^" else body) + "]", end + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + "(?:/.*)?")


def dockerignored(path: str, lines: list[str]) -> bool:
    """Whether ``path`` (relative to the context) stays out of the build context; the last matching
    pattern wins, ``!pattern`` re-includes."""
    ignored = False
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = str(PurePosixPath(line.lstrip("!").strip().lstrip("/")))
        if _ignore_regex(pattern).fullmatch(path):
            ignored = not negate
    return ignored


@pytest.fixture(scope="module")
def dockerignore() -> list[str]:
    return (ROOT / ".dockerignore").read_text().splitlines()


# --- docker-compose.yml ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def services(compose) -> dict[str, dict[str, Any]]:
    return compose["services"]


def environment(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {name: "" if value is None else str(value) for name, value in env.items()}


def interpolated(value: str) -> str:
    """The value as Compose hands it over: required variables (``:?``) as a stand-in, defaults applied."""
    return INTERPOLATION.sub(lambda m: m["arg"] if m["op"] in (":-", "-") else "stand-in", value)


def builds_this_image(service: dict[str, Any]) -> bool:
    build = service.get("build")
    if isinstance(build, dict):
        return (
            build.get("context", ".") in (".", "./") and build.get("dockerfile", "Dockerfile") == "Dockerfile"
        )
    return build in (".", "./")


def command(service: dict[str, Any], dockerfile: Dockerfile) -> list[str]:
    """The argv the container runs: compose's ``command``, else the image's CMD."""
    cmd = service.get("command")
    if cmd is None:
        return dockerfile.cmd if builds_this_image(service) else []
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def options(argv: list[str]) -> dict[str, str]:
    """``--name value`` pairs of a command line (a flag without a value maps to "true")."""
    found, i = {}, 0
    while i < len(argv):
        if argv[i].startswith("--"):
            name, _, value = argv[i][2:].partition("=")
            if not value and i + 1 < len(argv) and not argv[i + 1].startswith("--"):
                value, i = argv[i + 1], i + 1
            found[name] = value or "true"
        i += 1
    return found


def healthcheck(service: dict[str, Any], dockerfile: Dockerfile) -> list[str] | None:
    """The health probe a service's container runs (compose's, else the image's); None for none."""
    check = service.get("healthcheck")
    if check is None:
        return dockerfile.healthcheck if builds_this_image(service) else None
    if check.get("disable") or check.get("test") in (["NONE"], "NONE", None):
        return None
    test = check["test"]
    return ["CMD-SHELL", test] if isinstance(test, str) else [str(t) for t in test]


def container_ports(service: dict[str, Any], protocol: str = "tcp") -> set[int]:
    """Container side of each published port ("8000:8000", "127.0.0.1:8000:8000/tcp", long form)."""
    ports = set()
    for entry in service.get("ports", []):
        if isinstance(entry, dict):
            if entry.get("protocol", "tcp") == protocol:
                ports.add(int(entry["target"]))
            continue
        spec, _, proto = str(entry).partition("/")
        if (proto or "tcp") == protocol:
            ports.add(int(spec.rsplit(":", 1)[-1]))
    return ports


def serves(service: dict[str, Any], dockerfile: Dockerfile) -> bool:
    return command(service, dockerfile)[:2] == ["pharos", "serve"]


def serve_port(service: dict[str, Any], dockerfile: Dockerfile) -> int:
    """The port ``pharos serve`` listens on: its option, else PHAROS_PORT, else the settings' default."""
    env = dockerfile.env | environment(service) if builds_this_image(service) else environment(service)
    port = options(command(service, dockerfile)).get("port", env.get(f"{PREFIX}PORT"))
    return int(port) if port is not None else Settings.model_fields["port"].default


def urls(argv: list[str]) -> list[SplitResult]:
    """The http(s) URLs on a command line (a probe's ``python -c`` included)."""
    return [urlsplit(url) for url in re.findall(r"https?://[^\s'\"]+", " ".join(argv))]


def depends_on(service: dict[str, Any]) -> dict[str, dict[str, Any]]:
    deps = service.get("depends_on") or {}
    return {name: {} for name in deps} if isinstance(deps, list) else deps


@pytest.fixture(scope="module")
def pharos(services, dockerfile) -> dict[str, Any]:
    assert "pharos" in services and serves(services["pharos"], dockerfile)
    return services["pharos"]


def field(env_name: str) -> str:
    """``PHAROS_REDIS_URL`` → ``redis_url``, the Settings field pydantic-settings fills from it."""
    return env_name.removeprefix(PREFIX).lower()


# --- the checks ------------------------------------------------------------------------------------


def test_every_pharos_variable_is_a_setting_with_a_valid_value(services, dockerfile):
    for name, service in services.items():
        if not serves(service, dockerfile):
            continue
        env = {k: v for k, v in (dockerfile.env | environment(service)).items() if k.startswith(PREFIX)}
        unknown = sorted(k for k in env if field(k) not in Settings.model_fields)
        assert not unknown, f"service {name}: {unknown} name no field of service.settings.Settings"
        Settings(**{field(k): interpolated(v) for k, v in env.items()})  # raises on a bad value


def test_serve_options_are_settings_and_listen_on_all_interfaces(services, dockerfile):
    for name, service in services.items():
        if not serves(service, dockerfile):
            continue
        given = options(command(service, dockerfile)[2:])
        serve = get_command(cli).commands["serve"]
        accepted = {opt for param in serve.params for opt in param.opts}
        refused = sorted({f"--{o}" for o in given} - accepted)
        assert not refused, f"service {name}: `pharos serve` has no options {refused}"
        unknown = sorted(o for o in given if o.replace("-", "_") not in Settings.model_fields)
        assert not unknown, f"service {name}: `pharos serve` options {unknown} are no Settings fields"
        settings = Settings(**{o.replace("-", "_"): v for o, v in given.items()})
        host = given.get("host", environment(service).get(f"{PREFIX}HOST", settings.host))
        assert host == "0.0.0.0", f"service {name} listens on {host}: unreachable from outside the container"


def test_published_exposed_served_and_probed_ports_agree(pharos, dockerfile):
    port = serve_port(pharos, dockerfile)
    assert container_ports(pharos) == {port}, f"compose publishes {container_ports(pharos)}, serve: {port}"
    assert dockerfile.exposed_ports == {port}, f"EXPOSE {dockerfile.exposed_ports}, serve uses {port}"
    for probe in (dockerfile.healthcheck, healthcheck(pharos, dockerfile)):
        probed = {url.port or 80 for url in urls(probe or [])}
        assert probed == {port}, f"the health probe {probe} asks port {probed}, serve uses {port}"


def test_health_probes_hit_routes_of_the_app(services, dockerfile):
    routes = {route.path for route in create_app(Settings()).routes if "GET" in getattr(route, "methods", ())}
    liveness = {url.path for url in urls(dockerfile.healthcheck or [])}
    assert liveness == {"/healthz"}, f"the image's HEALTHCHECK probes {liveness}, not the liveness /healthz"
    for name, service in services.items():
        if serves(service, dockerfile):
            probed = {url.path for url in urls(healthcheck(service, dockerfile) or [])}
            assert probed and probed <= routes, f"{name} probes {probed}; the app serves {sorted(routes)}"


def test_redis_url_names_the_redis_service_and_its_port(pharos, services, dockerfile):
    url = urlsplit(environment(pharos)[f"{PREFIX}REDIS_URL"])
    assert url.scheme in ("redis", "rediss")
    assert url.hostname in services, f"Redis host {url.hostname!r} is no compose service"
    redis = services[url.hostname]
    assert str(redis.get("image", "")).startswith("redis:")
    redis_port = int(options(command(redis, dockerfile)).get("port", REDIS_DEFAULT_PORT))
    assert (url.port or REDIS_DEFAULT_PORT) == redis_port, (
        f"the URL says {url.port}, Redis listens on {redis_port}"
    )
    assert url.hostname in depends_on(pharos), "pharos must wait for its store"


def test_redis_persists_its_data(compose, services, dockerfile):
    redis = services["redis"]
    argv = command(redis, dockerfile)
    assert options(argv).get("appendonly") == "yes", "Redis without its append-only file loses leases"
    assert options(argv).get("appendfsync", "everysec") in ("everysec", "always")
    sources = set()
    for volume in redis.get("volumes", []):
        if isinstance(volume, dict):
            source, target = volume.get("source"), volume["target"]
        else:
            source, target = (str(volume).split(":") + [""])[:2]
        if target == "/data":
            sources.add(source)
    named = set(compose.get("volumes") or {})
    assert sources & named, f"no named volume ({named}) is mounted at /data (mounts: {sources})"


def test_the_bridge_is_optional(services, dockerfile, pharos):
    bridge = services["bridge"]
    assert bridge.get("profiles"), "the bridge must sit behind a profile so `docker compose up` skips it"
    argv = command(bridge, dockerfile)
    assert argv[:2] == ["pharos", "bridge"]
    server = urlsplit(options(argv)["server"])
    assert server.hostname in services and serves(services[server.hostname], dockerfile)
    assert server.port == serve_port(services[server.hostname], dockerfile)
    assert server.hostname in depends_on(bridge)
    for name, service in services.items():
        if not service.get("profiles"):
            profiled = [d for d in depends_on(service) if services[d].get("profiles")]
            assert not profiled, f"{name} starts by default but depends on {profiled}, which may not run"
            continue
        # Compose interpolates every service before it drops the inactive ones
        required = [
            m["name"] for m in INTERPOLATION.finditer(yaml.safe_dump(service)) if "?" in (m["op"] or "")
        ]
        assert not required, f"{name} is optional but requires {required}: a plain `docker compose up` fails"


def test_depends_on_conditions_can_be_met(services, dockerfile):
    for name, service in services.items():
        for target, spec in depends_on(service).items():
            assert target in services, f"{name} depends on unknown service {target}"
            condition = spec.get("condition", "service_started")
            assert condition in ("service_started", "service_healthy", "service_completed_successfully")
            if condition == "service_healthy":
                assert healthcheck(services[target], dockerfile), (
                    f"{name} waits for {target}'s missing health"
                )


def test_the_image_healthcheck_runs_only_where_the_server_does(services, dockerfile):
    for name, service in services.items():
        if builds_this_image(service) and not serves(service, dockerfile):
            probe = healthcheck(service, dockerfile)
            assert probe != dockerfile.healthcheck, f"{name} inherits the server's probe and is never healthy"


def test_the_admin_token_comes_from_the_runtime_environment(pharos, dockerfile):
    token = f"{PREFIX}ADMIN_TOKEN"
    baked = [a for kw in ("ENV", "ARG") for a in dockerfile.all(kw) if re.search(rf"\b{token}\b(?!_)", a)]
    assert not baked, f"the image bakes in the admin token: {baked}"
    value = environment(pharos)[token]
    match = INTERPOLATION.fullmatch(value)
    assert match and match["op"] == ":?", f"{token} must be required from the environment, not {value!r}"
    for env in (dockerfile.env, environment(pharos)):
        assert env.get(f"{PREFIX}INSECURE_NO_AUTH", "false").lower() in ("false", "0", "no", "")


def test_the_image_serves_without_torch_as_a_non_root_user(dockerfile):
    assert dockerfile.cmd[:2] == ["pharos", "serve"]
    assert dockerfile.last("ENTRYPOINT") is None, "an ENTRYPOINT would prefix the CMD"
    user = dockerfile.last("USER")
    assert user is not None and user.split(":")[0] not in ("root", "0"), f"the server runs as {user}"
    assert dockerfile.pip_installs, "the Dockerfile installs nothing"
    for arguments in dockerfile.pip_installs:
        assert not re.search(r"\btorch\b", arguments), f"torch in the image: {arguments}"
    extras = dockerfile.extras
    assert "service" in extras, f"the image must install the project with its service extra, not {extras}"
    assert not extras & {"train", "dev"}, f"training extras in the image: {extras & {'train', 'dev'}}"


def test_pyproject_provides_what_the_image_installs(dockerfile):
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    defined = project["project"].get("optional-dependencies", {})

    def requirements(extra: str) -> set[str]:
        assert extra in defined, f"the image installs extra {extra!r}, which pyproject.toml does not define"
        names = set()
        for requirement in defined[extra]:
            name = re.match(r"[A-Za-z0-9_.-]+", requirement).group(0).lower().replace("_", "-")
            if name == project["project"]["name"]:
                for inner in re.search(r"\[([^\]]*)\]", requirement).group(1).split(","):
                    names |= requirements(inner.strip())
            else:
                names.add(name)
        return names

    installed = set().union(*(requirements(extra) for extra in dockerfile.extras))
    assert "torch" not in installed, f"the extras {dockerfile.extras} pull in torch"
    assert {"fastapi", "uvicorn", "pydantic-settings", "onnxruntime"} <= installed
    # the console script imports `service` from the installed distribution, not from the working directory
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    assert any(re.fullmatch(pattern.replace("*", ".*"), "service") for pattern in include), (
        f"packages.find include {include} leaves out `service`: `pharos serve` cannot import it"
    )


def test_the_shipped_map_and_model_of_the_cmd_exist(dockerfile):
    assert any(sources == ["."] and dest == APP for sources, dest in dockerfile.copies()), (
        f"the build context must be copied to {APP}, where the CMD's paths point"
    )
    given = options(dockerfile.cmd[2:])
    for option in ("map", "model"):
        path = PurePosixPath(given[option])
        assert path.is_relative_to(APP), f"--{option} {path} is outside {APP}"
        assert (ROOT / path.relative_to(APP)).is_file(), f"--{option} {path}: no such file in the repository"
    card = card_path(ROOT / PurePosixPath(given["model"]).relative_to(APP))
    assert card.is_file(), f"the model's card {card.name} is missing"


def test_the_build_context_holds_what_the_build_needs_and_no_more(dockerfile, dockerignore):
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    packages = {p for p in packages if any(re.fullmatch(i.replace("*", ".*"), p) for i in include)}
    needed = ["pyproject.toml", project["project"]["readme"], "service/__init__.py"]
    needed += [f"{p}/__init__.py" for p in sorted(packages)]
    given = options(dockerfile.cmd[2:])
    model = PurePosixPath(given["model"]).relative_to(APP)
    needed += [str(PurePosixPath(given["map"]).relative_to(APP)), str(model), str(card_path(model))]
    dropped = [path for path in needed if dockerignored(path, dockerignore)]
    assert not dropped, f".dockerignore keeps {dropped} out of the build"
    for path in (
        ".git/HEAD",
        ".venv/bin/python",
        "tests/test_deployment.py",
        "runs/x/checkpoint.pt",
        ".env",
        ".pharos/admin-token",
        "service/__pycache__/app.cpython-311.pyc",
    ):
        assert dockerignored(path, dockerignore), f"{path} would be sent to the build (and maybe the image)"
