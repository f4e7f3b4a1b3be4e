# The local cluster: a Zenoh router, the learner, the commander and N rollout actors, each
# its own container, on a closed bus (mutual TLS, access control by certificate name).
# docs/operations.md, "The docker compose cluster", has the whole story.
#
#   deploy/build.sh                                     # the image usg:latest, no registry needed
#   docker-compose -f deploy/compose.yaml up -d --scale actor=4
#   docker-compose -f deploy/compose.yaml run --rm monitor        # live, in this terminal
#   docker-compose -f deploy/compose.yaml down -v                 # all gone, certificates too
#
# Settings come from the environment or deploy/.env (defaults after `:-`), never from
# the image: USG_ALGO (maddpg | pdrm-maddpg | pdrm-maddpg-ci | acs-acl | fre-ci | fre-ale),
# USG_SCENARIO (1 | 2 | … or a TOML file under runs/, as /runs/FILE), USG_EPISODES,
# USG_SEED (actor K plays seeds derived from it and K), USG_RUN (the run's name on the
# bus and its folder under runs/), USG_CONFIG (a learner TOML under runs/, as /runs/FILE),
# USG_MAX_ACTORS (actor certificates made: the most actors --scale may start),
# USG_RUNS (the host folder mounted as /runs, default the repository's runs/), USG_PORT
# (the router's port on the host), USG_BIND (the host address it is published on, default
# 127.0.0.1: this machine only), USG_IMAGE,
# USG_UID / USG_GID (who the roles run as: your own ids make runs/ yours).
#
# Certificates: the one-shot `certs` service makes a CA and every identity into five
# volumes, one per role; each container mounts only its own role's (an actor's holds the
# actors' keys, never the learner's, router's, commander's or monitor's). The open bus is
# the explicit override deploy/compose.open.yaml. The set is bound to USG_RUN: its rules
# open that run's keys alone, and a role started in another run refuses it (a new
# USG_RUN needs `docker-compose down -v`, or other volumes, for certificates of its own).
#
# Actors are one service scaled: replica K names itself actor K − 1 from its container's
# name (`--id auto`), so ids and seeds are distinct and a restarted replica keeps its own.

x-image: &image
  image: ${USG_IMAGE:-usg:latest}
  user: "${USG_UID:-10001}:${USG_GID:-10001}"
  environment:
    RUST_LOG: ${RUST_LOG:-info}

x-role: &role
  <<: *image
  restart: on-failure
  depends_on:
    router:
      condition: service_healthy

services:
  certs:
    <<: *image
    command: ["certs", "/certs", "--split", "--if-missing", "--run", "${USG_RUN:-cluster}",
              "--actors", "${USG_MAX_ACTORS:-16}", "--host", "router"]
    volumes:
      - certs-router:/certs/router
      - certs-learner:/certs/learner
      - certs-commander:/certs/commander
      - certs-monitor:/certs/monitor
      - certs-actors:/certs/actors

  router:
    <<: *image
    restart: on-failure
    depends_on:
      certs:
        condition: service_completed_successfully
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--secure", "/certs"]
    volumes: ["certs-router:/certs:ro"]
    # From the host: `usg monitor --mode client --connect tls/127.0.0.1:7447 --secure DIR`
    # with the monitor's certificates copied out (docs/operations.md).
    # USG_BIND=0.0.0.0 (or one of the host's addresses) lets actors on other machines in.
    ports: ["${USG_BIND:-127.0.0.1}:${USG_PORT:-7447}:7447"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--role", "router", "--as", "self",
             "--mode", "client", "--connect", "tls/127.0.0.1:7447", "--secure", "/certs",
             "--connect-timeout", "3"]
      interval: 5s
      timeout: 10s
      retries: 12

  learner:
    <<: *role
    command: ["learner", "--run", "${USG_RUN:-cluster}", "--algo", "${USG_ALGO:-acs-acl}",
              "--scenario", "${USG_SCENARIO:-1}", "--seed", "${USG_SEED:-0}",
              "--episodes", "${USG_EPISODES:-400}", "--out", "/runs/${USG_RUN:-cluster}",
              "--config", "${USG_CONFIG:-/dev/null}",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
    volumes: ["certs-learner:/certs:ro", "${USG_RUNS:-../runs}:/runs"]
    # The learner writes its final checkpoint on SIGTERM: give it the time.
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "learner", "--as", "self", "--wait", "2",
             "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
      interval: 5s
      timeout: 20s
      retries: 24

  commander:
    <<: *role
    command: ["commander", "--run", "${USG_RUN:-cluster}",
              "--log", "/runs/${USG_RUN:-cluster}/commander.jsonl",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
    volumes: ["certs-commander:/certs:ro", "${USG_RUNS:-../runs}:/runs"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "commander", "--as", "self", "--wait", "2",
             "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
      interval: 5s
      timeout: 20s
      retries: 24

  actor:
    <<: *role
    depends_on:
      router:
        condition: service_healthy
      learner:
        condition: service_healthy
    command: ["actor", "--run", "${USG_RUN:-cluster}", "--id", "auto",
              "--scenario", "${USG_SCENARIO:-1}", "--seed", "${USG_SEED:-0}",
              "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
    volumes: ["certs-actors:/certs:ro", "${USG_RUNS:-../runs}:/runs:ro"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "actor", "--id", "auto", "--as", "self", "--wait", "2",
             "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
      interval: 5s
      timeout: 20s
      retries: 24

  # `docker-compose -f deploy/compose.yaml run --rm monitor`: every topic of the run, live.
  monitor:
    <<: *image
    profiles: ["tools"]
    depends_on:
      router:
        condition: service_healthy
    command: ["monitor", "--run", "${USG_RUN:-cluster}",
              "--mode", "client", "--connect", "tls/router:7447", "--secure", "/certs"]
    volumes: ["certs-monitor:/certs:ro"]

  # TensorBoard over every run under runs/ (its image: deploy/build-tensorboard.sh):
  #   docker-compose -f deploy/compose.yaml --profile tensorboard up -d tensorboard
  # then http://127.0.0.1:6006 (USG_TENSORBOARD_PORT). It reads the run folders only.
  tensorboard:
    image: ${USG_TENSORBOARD_IMAGE:-usg-tensorboard:latest}
    profiles: ["tensorboard"]
    user: "${USG_UID:-10001}:${USG_GID:-10001}"
    restart: on-failure
    command: ["--logdir", "/runs", "--host", "0.0.0.0", "--port", "6006", "--reload_interval", "15"]
    volumes: ["${USG_RUNS:-../runs}:/runs:ro"]
    ports: ["127.0.0.1:${USG_TENSORBOARD_PORT:-6006}:6006"]

volumes:
  certs-router:
  certs-learner:
  certs-commander:
  certs-monitor:
  certs-actors:
