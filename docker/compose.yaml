# MPC Studio with PostgreSQL and a Ray cluster (a head and a worker; runs and batch members
# run on Ray actors): `MPC_STUDIO_TOKEN=... docker compose -f docker/compose.yaml up` (from the
# repository root). The studio is then at http://localhost:8000 (token required: the API binds
# all interfaces inside its container). More workers: `--scale ray-worker=N`. See
# docker/README.md.
name: mpc-studio

services:
  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: mpc-studio:latest
    command: ["serve"]
    environment:
      MPC_STUDIO_TOKEN: ${MPC_STUDIO_TOKEN:?set MPC_STUDIO_TOKEN}
      MPC_STUDIO_DATABASE_URL: postgresql+psycopg://mpc:${POSTGRES_PASSWORD:-mpc}@postgres:5432/mpc_studio
      MPC_STUDIO_EXECUTOR: ray
      MPC_STUDIO_RAY_ADDRESS: ray-head:6379
      MPC_STUDIO_DATA_DIR: /data
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - studio-data:/data
    depends_on:
      postgres:
        condition: service_healthy
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  # the Ray cluster: the same image (the project's code must be importable on every node)
  ray-head:
    image: mpc-studio:latest
    entrypoint: ["ray"]
    command: ["start", "--head", "--port=6379", "--num-cpus=${RAY_HEAD_CPUS:-1}", "--include-dashboard=false", "--disable-usage-stats", "--block"]
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 10s
      timeout: 10s
      retries: 12
    restart: unless-stopped

  ray-worker:
    image: mpc-studio:latest
    entrypoint: ["ray"]
    command: ["start", "--address=ray-head:6379", "--num-cpus=${RAY_WORKER_CPUS:-2}", "--disable-usage-stats", "--block"]
    shm_size: 2gb
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: mpc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mpc}
      POSTGRES_DB: mpc_studio
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mpc -d mpc_studio"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

volumes:
  studio-data:
  postgres-data:
