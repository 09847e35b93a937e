# PostgreSQL, three identical isac-uav replicas sharing it, and nginx publishing one port:
#
#   docker compose -f docker/compose.yaml up --build        # then http://127.0.0.1:8080
#
# Every replica runs `isac-uav serve` (HTTP API and workers). Jobs live in PostgreSQL, so any
# replica answers for any job, and the queue is shared. Change the password (or use a secret)
# for anything but a local try-out. More replicas: `--scale isac-uav=5` or deploy.replicas.
# To scale HTTP and solving separately, run these replicas with ISAC_UAV_API_ONLY=true and add a
# service with `command: ["isac-uav", "worker", "--health-addr", "0.0.0.0:8081"]` (same
# environment, healthcheck on :8081/healthz).
name: isac-uav

x-isac-uav-env: &isac-uav-env
  ISAC_UAV_DATABASE_URL: "postgres://isac:isac@postgres:5432/isac"
  ISAC_UAV_ADDR: "0.0.0.0:8080"
  ISAC_UAV_WORKERS: "2"
  ISAC_UAV_QUEUE_CAPACITY: "64"
  ISAC_UAV_MAX_BODY_BYTES: "4194304"
  ISAC_UAV_SYNC_TIMEOUT_S: "30"
  ISAC_UAV_SHUTDOWN_GRACE_S: "20"
  ISAC_UAV_LOG_FORMAT: "json"
  ISAC_UAV_RESULT_TTL: "7d"
  ISAC_UAV_MAX_STORED_JOBS: "10000"
  # ISAC_UAV_API_KEY: "change-me"
  # ISAC_UAV_CORS_ORIGINS: "http://localhost:3000,https://ui.example"
  RUST_LOG: "info"

services:
  postgres:
    image: docker.io/library/postgres:17-bookworm
    environment:
      POSTGRES_USER: "isac"
      POSTGRES_PASSWORD: "isac"
      POSTGRES_DB: "isac"
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "isac", "-d", "isac"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    volumes:
      - postgres-data:/var/lib/postgresql/data
    restart: unless-stopped

  isac-uav:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: isac-uav:latest
    command: ["isac-uav", "serve", "--addr", "0.0.0.0:8080"]
    environment: *isac-uav-env
    deploy:
      replicas: 3
    depends_on:
      postgres:
        condition: service_healthy
    # No published port: only the load balancer is reachable from outside.
    expose:
      - "8080"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 10s
    # Longer than ISAC_UAV_SHUTDOWN_GRACE_S so running jobs can finish on `docker compose down`.
    stop_grace_period: 30s
    restart: unless-stopped

  lb:
    image: docker.io/library/nginx:1.28-alpine
    ports:
      - "8080:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      isac-uav:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
    restart: unless-stopped

volumes:
  postgres-data:
