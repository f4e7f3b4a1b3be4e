# The cluster's image built from the sources, for an engine that reaches a registry
# (`deploy/build.sh --multi-stage`; without a registry, `deploy/build.sh` makes the same
# image from the host's binary). Every role is `usg <role> …` (deploy/compose.yaml).
# The repository root is the context. The crates' downloads and compiled dependencies
# live in BuildKit cache mounts, apart from the sources: after the first build (about 20
# minutes on two cores for zenoh and burn) an edit recompiles only the project's crates.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin usg && cp target/release/usg /usg

FROM debian:bookworm-slim
COPY --from=build /usg /usr/local/bin/usg
# The user the roles run as; /runs (the run folders) and the certificate volumes' mount
# points are writable by whichever user a cluster runs them as (USG_UID).
RUN useradd --uid 10001 --home-dir /runs --no-create-home usg \
    && mkdir -p /runs /certs/router /certs/learner /certs/commander /certs/monitor /certs/actors \
    && chown 10001:10001 /runs && chmod 1777 /certs/*
USER 10001:10001
WORKDIR /runs
VOLUME ["/runs"]
ENTRYPOINT ["/usr/local/bin/usg"]
CMD ["--help"]
