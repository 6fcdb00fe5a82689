# The Pharos service: `pharos serve` with the runtime extra only (no torch), the shipped map and
# model, as a non-root user. The admin token comes from the environment at run time:
#   docker build -t pharos . && docker run -p 8000:8000 -e PHAROS_ADMIN_TOKEN=... pharos
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN groupadd --system --gid 10001 pharos \
 && useradd --system --uid 10001 --gid pharos --home-dir /var/lib/pharos --create-home \
        --shell /usr/sbin/nologin pharos

WORKDIR /app
COPY . /app
# Editable, so the installed `service` package lives in /app: its ROOT (the parent of the package)
# is /app, where maps/, models/ and any non-Python files next to the code are, with no package-data.
RUN pip install --no-cache-dir -e "/app[service]"
# Our modules' bytecode, compiled once here (PYTHONDONTWRITEBYTECODE keeps Python from writing it
# at run time, and compiling 70 modules at every start is a fifth of a cold start)
RUN python -m compileall -q /app/airspace /app/service /app/clients /app/pharos

USER 10001:10001
# A writable working directory; a generated admin token (when none is given) lands here, not in /app.
WORKDIR /var/lib/pharos
ENV PHAROS_ADMIN_TOKEN_FILE=/var/lib/pharos/admin-token

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
CMD ["pharos", "serve", "--host", "0.0.0.0", "--port", "8000", \
     "--map", "/app/maps/helsinki-block.json", "--model", "/app/models/pharos-mappo.onnx"]
