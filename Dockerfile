# kerb training service.
#   docker build -t kerb .
#   docker run -p 8080:8080 -v kerb-data:/data kerb
# The build runs the same command as .ci/run: `cargo build --locked --release`.
#
# Without a Docker engine or a registry (the development and CI machines), scripts/container.sh
# makes the base images below from Debian's packages and builds this file with podman; with
# `--binary target/release/kerb` it sets KERB_BINARY_FROM so that the runtime stage takes a kerb
# built beforehand instead of compiling it again (see the README's container section).

# The stage the runtime copies /usr/local/bin/kerb from: `builder`, which compiles it from this
# source (the default, and what `docker build .` does), or an image holding a kerb built
# beforehand at that path.
ARG KERB_BINARY_FROM=builder

FROM rust:1.95-slim-bookworm AS builder
WORKDIR /src
# libsqlite3 is bundled and compiled by `cc`; candle needs only a C/C++ toolchain.
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential pkg-config \
 && rm -rf /var/lib/apt/lists/*
# The whole tree (less .dockerignore): Cargo checks every target the manifest names.
COPY . .
# The release profile keeps line tables for backtraces; compressed, they cost a third as much.
# A cache mount keeps target/ between builds (BuildKit and buildah), so a changed source file
# recompiles its crate, not the dependencies.
RUN --mount=type=cache,target=/src/target,id=kerb-target \
    cargo build --locked --release --bin kerb \
 && objcopy --compress-debug-sections=zlib target/release/kerb /usr/local/bin/kerb

FROM ${KERB_BINARY_FROM} AS binary

FROM debian:bookworm-slim AS runtime
# curl only for the HEALTHCHECK.
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin kerb \
 && mkdir -p /data && chown kerb:kerb /data
COPY --from=binary /usr/local/bin/kerb /usr/local/bin/kerb
USER kerb
ENV KERB_BIND=0.0.0.0:8080 \
    KERB_DATA_DIR=/data \
    RUST_LOG=info,tower_http=info,sqlx=warn
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# SIGTERM (docker stop) shuts down gracefully: running jobs checkpoint and go back to the queue.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/kerb"]
CMD ["serve"]
