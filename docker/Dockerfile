# mambatalk-server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t mambatalk-server .
# The runtime-base stage (under both final stages) is what server/tests/binary.rs starts
# (entrypoint, command and every ENV line, with the bind port and the web-root path mapped
# to the test machine).
#
# Two final stages on the same runtime base, differing only in where the binary comes from:
#   runtime   (default, last) compiles it in the Rust stage;
#   prebuilt  takes docker/prebuilt/mambatalk-server from the build context, a binary built
#             outside (cargo build --release -p mambatalk-server, then strip); no Rust image
#             is needed:
#   docker build -f docker/Dockerfile --target prebuilt -t mambatalk-server .
# docker/smoke.sh builds the prebuilt target with podman and tests it (docs/DEPLOY.md).

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p mambatalk-server \
 && strip target/release/mambatalk-server

# The web client without the parts of node_modules/ the page never loads (three.js and
# three-vrm ship 30 MB of sources, examples and type files; the page needs the 3.3 MB
# web_client/vendor.txt lists). Without web_client/node_modules/ the page runs without the
# avatar view, as outside the image.
FROM debian:bookworm-slim AS web
COPY web_client /tmp/web
RUN set -e; mkdir -p /app/web_client; cd /tmp/web; \
    for f in * .[!.]*; do if [ -e "$f" ] && [ "$f" != node_modules ]; then cp -r "$f" /app/web_client/; fi; done; \
    if [ -d node_modules ]; then \
      grep -v '^#' vendor.txt | while read -r f; do [ -z "$f" ] || cp --parents "$f" /app/web_client/; done; \
    fi

FROM debian:bookworm-slim AS runtime-base
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin mambatalk
COPY --from=web /app/web_client /app/web_client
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

FROM runtime-base AS prebuilt
COPY docker/prebuilt/mambatalk-server /usr/local/bin/mambatalk-server

FROM runtime-base AS runtime
COPY --from=build /src/target/release/mambatalk-server /usr/local/bin/mambatalk-server
