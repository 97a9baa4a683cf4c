# syntax=docker/dockerfile:1
# MPC Studio: the API server with its worker processes, as `make serve` runs it
# (`mpc-studio serve`), on PostgreSQL or the embedded SQLite file under /data.
#
#   docker build -f docker/Dockerfile -t mpc-studio .          (from the repository root)
#   docker compose -f docker/compose.yaml up                    (api, postgres, Ray head and worker; docker/README.md)

# ---- build: a virtual environment with the pinned dependencies and the project ----------------
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
RUN python -m venv /opt/venv
COPY pyproject.toml constraints.txt README.md ./
COPY solvers ./solvers
COPY server ./server
COPY problems ./problems
COPY frontend ./frontend
# editable: the server finds the studio's static files in /app/frontend beside /app/server
RUN /opt/venv/bin/pip install --upgrade pip \
 && /opt/venv/bin/pip install -c constraints.txt -e ".[postgres,ray]"

# ---- run: the slim base, the environment and the sources, a non-root user ----------------------
FROM python:3.11-slim AS run
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPC_STUDIO_HOST=0.0.0.0 \
    MPC_STUDIO_PORT=8000 \
    MPC_STUDIO_DATA_DIR=/data
RUN groupadd --system mpc && useradd --system --gid mpc --home-dir /app --shell /usr/sbin/nologin mpc \
 && mkdir -p /data && chown mpc:mpc /data
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=mpc:mpc /app /app
WORKDIR /app
USER mpc
VOLUME ["/data"]
EXPOSE 8000
# a non-loopback bind needs MPC_STUDIO_TOKEN (the server refuses to start without one); the
# health check sends it, as every client must
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; r = urllib.request.Request('http://127.0.0.1:' + os.environ.get('MPC_STUDIO_PORT', '8000') + '/api/health', headers={'Authorization': 'Bearer ' + os.environ.get('MPC_STUDIO_TOKEN', '')}); urllib.request.urlopen(r, timeout=4)"]
ENTRYPOINT ["mpc-studio"]
CMD ["serve"]
