# syntax=docker/dockerfile:1
# postfitd in a container: one container per scanner, its data directory a volume.
#
#   docker build -t postfitd --build-arg POSTFITD_GIT_COMMIT=$(git rev-parse HEAD) .
#   docker run -d --name postfitd-a -p 127.0.0.1:50051:50051 -p 127.0.0.1:9464:9464 \
#       -v postfit-a:/var/lib/postfit postfitd
#
# Inside the container the daemon listens on 0.0.0.0 (so the published ports reach
# it) and warns that it does so without authentication: publish the ports on
# loopback, as above, or behind whatever authenticates your clients.

FROM rust:1.95-bookworm AS builder
# postfitd depends on no plotting or font crate (the PNG drawing lives in postfitctl
# and postfit-sim, which this image does not build), so the builder needs no system
# packages beyond the Rust image's.
WORKDIR /src
COPY . .
# The commit each frame's metadata records (software.git_commit): the build context has
# no .git/, so without `--build-arg POSTFITD_GIT_COMMIT=$(git rev-parse HEAD)` it says
# "unknown".
ARG POSTFITD_GIT_COMMIT=
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/usr/local/cargo/git \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin postfitd \
 && install -D -m 0755 target/release/postfitd /out/postfitd

FROM debian:bookworm-slim
# postfitd links only the C library (`ldd postfitd`: libc, libgcc_s, libm): no fonts,
# no fontconfig, no OpenSSL (TLS is rustls).
RUN useradd --system --uid 10001 --user-group --no-create-home \
        --home-dir /var/lib/postfit --shell /usr/sbin/nologin postfit \
 && install -d -m 0750 -o postfit -g postfit /var/lib/postfit
COPY --from=builder /out/postfitd /usr/local/bin/postfitd
COPY deploy/postfitd.toml /etc/postfit/postfitd.toml
# Environment overrides the file (POSTFIT_<SECTION>__<KEY>). Tokens: mount a file of
# [[auth.tokens]] tables and name it in POSTFIT_AUTH__TOKENS_FILE (deploy/README.md).
ENV POSTFIT_SERVER__LISTEN=0.0.0.0:50051 \
    POSTFIT_METRICS__LISTEN=0.0.0.0:9464 \
    POSTFIT_STORAGE__DATA_DIR=/var/lib/postfit
USER postfit
VOLUME /var/lib/postfit
EXPOSE 50051 9464
# No HEALTHCHECK: Debian packages no gRPC health probe and the slim image has no HTTP
# client. Probe grpc.health.v1 from outside (grpcurl, grpc-health-probe, or an
# orchestrator's native gRPC probe), or scrape /metrics.
# SIGTERM parks the scanner; give it time: `docker stop -t 60`.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/postfitd", "--config", "/etc/postfit/postfitd.toml"]
