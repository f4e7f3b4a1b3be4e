# The cluster's one image: every role is `usg <role> …` (deploy/docker-compose.yml).
# Built from the repository root as its context: `docker compose -f deploy/docker-compose.yml build`.
# The build stage compiles zenoh and burn from scratch (about 20 minutes on two cores).
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin usg

FROM debian:bookworm-slim
COPY --from=build /src/target/release/usg /usr/local/bin/usg
# Runs are written under /runs (a volume); the learner resumes from what it finds there.
WORKDIR /runs
ENTRYPOINT ["usg"]
CMD ["--help"]
