# syntax=docker/dockerfile:1
# The one mqmt binary in a slim runtime image. Build from the repository
# root:
#
#   docker build -f deploy/Dockerfile -t mqmt:0.1.0 .
#
# No Docker engine runs where this project is developed, so this file is
# kept right by reading it (see the README): every step is one a fresh
# machine with only cargo would take, and the build needs no protoc (the
# proto is compiled by protox).

# ---- build
FROM rust:1.95-bookworm AS build
# iceoryx2's platform layer runs bindgen, which needs libclang.
RUN apt-get update \
    && apt-get install -y --no-install-recommends clang libclang-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# BuildKit's cache mounts keep the registry and the build between builds.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin mqmt \
    && strip target/release/mqmt \
    && cp target/release/mqmt /usr/local/bin/mqmt

# ---- run
FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --uid 10001 --create-home --shell /usr/sbin/nologin mqmt \
    && mkdir -p /data /run/mqmt /tmp/iceoryx2 \
    && chown mqmt:mqmt /data /run/mqmt /tmp/iceoryx2
COPY --from=build /usr/local/bin/mqmt /usr/local/bin/mqmt
USER 10001
WORKDIR /home/mqmt
# The coordinator's port, its probe port, a learner's and a shard's.
EXPOSE 50051 8081 50052 50061
ENTRYPOINT ["/usr/local/bin/mqmt"]
CMD ["--help"]
