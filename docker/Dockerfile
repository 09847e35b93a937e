# syntax=docker/dockerfile:1
# Build context: the repository root, e.g.
#   docker build -f docker/Dockerfile -t isac-uav .

# ---- build stage -------------------------------------------------------------
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin isac-uav

# ---- runtime stage -----------------------------------------------------------
FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 isac \
    && useradd --system --uid 10001 --gid isac --no-create-home --shell /usr/sbin/nologin isac \
    && mkdir -p /var/lib/isac-uav \
    && chown isac:isac /var/lib/isac-uav
COPY --from=build /src/target/release/isac-uav /usr/local/bin/isac-uav
USER isac:isac
ENV ISAC_UAV_ADDR=0.0.0.0:8080 \
    ISAC_UAV_DATA_DIR=/var/lib/isac-uav \
    ISAC_UAV_LOG_FORMAT=json \
    RUST_LOG=info
# Jobs and results (SQLite); mount a volume here to keep them across containers.
VOLUME /var/lib/isac-uav
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=5s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
STOPSIGNAL SIGTERM
CMD ["isac-uav", "serve", "--addr", "0.0.0.0:8080"]
