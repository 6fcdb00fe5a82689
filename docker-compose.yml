# Pharos with Redis as its shared store:
#   PHAROS_ADMIN_TOKEN=$(openssl rand -hex 32) docker compose up -d
# The MAVLink bridge starts only with its profile:
#   PHAROS_BRIDGE_TOKEN=... docker compose --profile bridge up -d
services:
  pharos:
    build: .
    image: pharos:local
    ports:
      - "8000:8000"
    environment:
      PHAROS_REDIS_URL: redis://redis:6379/0
      PHAROS_ADMIN_TOKEN: ${PHAROS_ADMIN_TOKEN:?set PHAROS_ADMIN_TOKEN}
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped
    # readiness, not just liveness: the bridge waits for a loaded map and model and a running tick
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  redis:
    image: redis:7-alpine
    # append-only file, fsync once a second: a restart loses at most a second of leases
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    restart: unless-stopped
    healthcheck:
      # PONG only: while Redis loads its append-only file, ping answers LOADING
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10

  bridge:
    profiles: ["bridge"]
    build: .
    image: pharos:local
    command: ["pharos", "bridge", "--mavlink", "udpin:0.0.0.0:14550", "--server", "http://pharos:8000"]
    environment:
      PHAROS_BRIDGE_TOKEN: ${PHAROS_BRIDGE_TOKEN:-}
    ports:
      - "14550:14550/udp"
    depends_on:
      pharos:
        condition: service_healthy
    restart: unless-stopped
    # the image's HEALTHCHECK probes the server's port, which the bridge does not listen on
    healthcheck:
      disable: true

  # zones (docs/protocol.md, "Zones"): two `pharos serve` instances sharing one zoned airspace on
  # the same Redis (its db 1), each ticking half the zones; a UAV or an operator may use either
  # (ports 8001 and 8002). Kill one and the other takes its zones a TTL (0.5 s) later:
  #   docker compose --profile zones up -d zone-a zone-b
  zone-a:
    profiles: ["zones"]
    build: .
    image: pharos:local
    ports:
      - "8001:8000"
    environment:
      PHAROS_REDIS_URL: redis://redis:6379/1
      PHAROS_ZONE_SIZE: "40"
      PHAROS_INSTANCE_ID: zone-a
      # (unset: zone-a writes a new one to the shared volume, and zone-b, started after it, reads it)
      PHAROS_ADMIN_TOKEN: ${PHAROS_ADMIN_TOKEN:-}
    volumes:
      - zones-admin:/var/lib/pharos
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  zone-b:
    profiles: ["zones"]
    build: .
    image: pharos:local
    ports:
      - "8002:8000"
    environment:
      PHAROS_REDIS_URL: redis://redis:6379/1
      PHAROS_ZONE_SIZE: "40"
      PHAROS_INSTANCE_ID: zone-b
      PHAROS_ADMIN_TOKEN: ${PHAROS_ADMIN_TOKEN:-}
    volumes:
      - zones-admin:/var/lib/pharos
    depends_on:
      redis:
        condition: service_healthy
      zone-a:
        condition: service_healthy
    restart: unless-stopped
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

volumes:
  redis-data:
  zones-admin:
