# flowret's container image: a release build in a Rust image, the binary alone in a slim
# Debian runtime (CA certificates for s3://, gs://, az:// roots over TLS).
#
#   docker build -f deploy/Dockerfile -t flowret:latest .
#
# Every recipe under deploy/ runs this image's `flowret` with a root on an object store.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# The manifest and lock file first, so the dependency build is cached apart from the sources.
COPY Cargo.toml Cargo.lock ./
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && cargo build --release --locked \
    && rm -rf src
COPY src ./src
COPY pipelines ./pipelines
COPY data ./data
COPY schemas ./schemas
RUN touch src/main.rs src/lib.rs && cargo build --release --locked

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/flowret /usr/local/bin/flowret
COPY --from=build /src/pipelines /opt/flowret/pipelines
# Workers are stateless: every table, ledger record and model lives under the root.
RUN useradd --create-home --uid 10001 flowret
USER flowret
WORKDIR /home/flowret
ENTRYPOINT ["flowret"]
CMD ["--help"]
