# MPC Studio with PostgreSQL: `MPC_STUDIO_TOKEN=... docker compose -f docker/compose.yaml up`
# (from the repository root). The studio is then at http://localhost:8000 (token required:
# the API binds all interfaces inside its container). See docker/README.md.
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
      MPC_STUDIO_WORKERS: ${MPC_STUDIO_WORKERS:-2}
      MPC_STUDIO_DATA_DIR: /data
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - studio-data:/data
    depends_on:
      postgres:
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
