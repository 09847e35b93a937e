# syntax=docker/dockerfile:1
# Multi-stage build of the isac-uav service image. Build context: the repository root.
#
#   docker build -f docker/Dockerfile -t isac-uav .
#
# RUST_IMAGE and RUNTIME_IMAGE default to the official images; scripts/container-test passes
# local stand-ins built with mmdebstrap (no image registry is reachable on the project's
# machines). Both must be Debian bookworm so the binary's glibc matches.
ARG RUST_IMAGE=docker.io/library/rust:1.95.0-slim-bookworm
ARG RUNTIME_IMAGE=docker.io/library/debian:bookworm-slim

# ---- build stage -------------------------------------------------------------
FROM ${RUST_IMAGE} AS build
WORKDIR /src
COPY . .
# The cache mounts keep compiled dependencies and downloaded crates between builds, so a rebuild
# after a source change recompiles only this crate. A cache mount is not part of the layer, hence
# the copy of the binary out of target/. No system LAPACK or BLAS is needed: the routines of
# Clarabel's semidefinite cone are built in (src/linalg).
RUN --mount=type=cache,id=isac-uav-target,target=/src/target \
    --mount=type=cache,id=isac-uav-cargo-registry,target=/usr/local/cargo/registry \
    cargo build --release --locked --bin isac-uav \
    && install -D -m 0755 target/release/isac-uav /out/isac-uav

# ---- runtime stage -----------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime
# curl is for the HEALTHCHECK. The install is skipped when the base image already has it and the
# CA bundle (the offline stand-in of scripts/container-test); debian:bookworm-slim has neither.
RUN set -eu; \
    if ! command -v curl >/dev/null 2>&1 || [ ! -s /etc/ssl/certs/ca-certificates.crt ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends ca-certificates curl; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    groupadd --system --gid 10001 isac; \
    useradd --system --uid 10001 --gid isac --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin isac; \
    mkdir -p /var/lib/isac-uav; \
    chown isac:isac /var/lib/isac-uav; \
    chmod 0750 /var/lib/isac-uav
COPY --from=build /out/isac-uav /usr/local/bin/isac-uav
USER 10001:10001
ENV ISAC_UAV_ADDR=0.0.0.0:8080 \
    ISAC_UAV_DATA_DIR=/var/lib/isac-uav \
    ISAC_UAV_LOG_FORMAT=json \
    RUST_LOG=info
# Jobs and results (SQLite) unless ISAC_UAV_DATABASE_URL points at PostgreSQL; mount a volume
# here to keep them across containers.
VOLUME /var/lib/isac-uav
WORKDIR /var/lib/isac-uav
EXPOSE 8080
# For `isac-uav worker --health-addr 0.0.0.0:8081` override the check with that port.
HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
    CMD curl -fsS -o /dev/null http://127.0.0.1:8080/healthz || exit 1
STOPSIGNAL SIGTERM
CMD ["isac-uav", "serve", "--addr", "0.0.0.0:8080"]
