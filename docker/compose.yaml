# docker compose -f docker/compose.yaml up --build
services:
  isac-uav:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: isac-uav:latest
    ports:
      - "8080:8080"
    environment:
      ISAC_UAV_ADDR: "0.0.0.0:8080"
      ISAC_UAV_WORKERS: "2"
      ISAC_UAV_QUEUE_CAPACITY: "64"
      ISAC_UAV_MAX_BODY_BYTES: "4194304"
      ISAC_UAV_SYNC_TIMEOUT_S: "30"
      ISAC_UAV_SHUTDOWN_GRACE_S: "20"
      ISAC_UAV_LOG_FORMAT: "json"
      ISAC_UAV_DATA_DIR: "/var/lib/isac-uav"
      ISAC_UAV_RESULT_TTL: "7d"
      ISAC_UAV_MAX_STORED_JOBS: "10000"
      # ISAC_UAV_API_KEY: "change-me"
      # ISAC_UAV_CORS_ORIGINS: "http://localhost:3000,https://ui.example"
      RUST_LOG: "info"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 5s
    # Longer than --shutdown-grace-s so running jobs can finish on `docker compose down`.
    stop_grace_period: 30s
    volumes:
      - isac-uav-data:/var/lib/isac-uav
    restart: unless-stopped

volumes:
  isac-uav-data:
