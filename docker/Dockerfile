# mambatalk-server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t mambatalk-server .
# The runtime stage is what server/tests/binary.rs starts (entrypoint, command and every
# ENV line below, with the bind port and the web-root path mapped to the test machine).
#
# BINARY picks where the server binary comes from; both give the same runtime stage:
#   build     (default) compile it in the Rust stage below;
#   prebuilt  take docker/prebuilt/mambatalk-server from the build context, a binary built
#             outside (cargo build --release -p mambatalk-server, then strip), so no Rust
#             image is needed:
#   docker build -f docker/Dockerfile --build-arg BINARY=prebuilt -t mambatalk-server .
# docker/smoke.sh builds and tests the image with podman (docs/DEPLOY.md).
ARG BINARY=build

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p mambatalk-server \
 && strip target/release/mambatalk-server

FROM scratch AS prebuilt
COPY docker/prebuilt/mambatalk-server /src/target/release/mambatalk-server

FROM ${BINARY} AS binary

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin mambatalk
COPY --from=binary /src/target/release/mambatalk-server /usr/local/bin/mambatalk-server
COPY web_client /app/web_client
ENV MAMBATALK_BIND=0.0.0.0:8080
ENV MAMBATALK_WEB_ROOT=/app/web_client
ENV MAMBATALK_MAX_SESSIONS=64
ENV MAMBATALK_IDLE_TIMEOUT_SECONDS=30
ENV RUST_LOG=info
USER mambatalk
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD ["curl", "-fsS", "http://127.0.0.1:8080/ready"]
ENTRYPOINT ["/usr/local/bin/mambatalk-server"]
CMD ["--workers", "2"]
