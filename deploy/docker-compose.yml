# The local cluster: a Zenoh router, the learner, the commander and four rollout actors,
# each its own container, every role a client of the router (docs/operations.md, "The
# docker compose cluster").
#
#   docker compose -f deploy/docker-compose.yml up --build      # Ctrl-C stops; `up` again resumes
#   usg monitor --run cluster --mode client --connect tcp/127.0.0.1:7447   # from the host
#   tensorboard --logdir runs/cluster/tb
#
# Settings, from the environment or a `.env` file beside this one (defaults after `:-`):
#   USG_ALGO      maddpg | pdrm-maddpg | pdrm-maddpg-ci | acs-acl | fre-ci | fre-ale
#   USG_SCENARIO  1 | 2 | 1-paper-time | 2-paper-time (or a TOML file under runs/, as /runs/FILE)
#   USG_EPISODES  the learner ends the run after this many episodes
#   USG_SEED      the run's seed; actor K plays seeds derived from it and K
#   USG_OUT       the run folder inside the containers (runs/ on the host is /runs)
# The actors ask the commander as μ_CI says (`--ask-learned`), which a run without CI never
# publishes, so with `maddpg`, `pdrm-maddpg` or `fre-ci` they never ask and the commander
# idles. More actors: copy an actor service with the next `--id`. A role that finds no
# router waits for it up to `--connect-timeout` seconds (60 by default), so the services
# may start in any order; `restart: on-failure` brings back a role that failed, and the
# learner and actors resume (the learner from its checkpoint, actors from its weights).

x-image: &image
  image: usg:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile

x-role: &role
  <<: *image
  restart: on-failure
  depends_on: [router]
  environment:
    RUST_LOG: info

x-actor: &actor
  <<: *role
  depends_on: [router, learner]

services:
  router:
    <<: *image
    restart: on-failure
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]

  learner:
    <<: *role
    command: ["learner", "--run", "cluster", "--algo", "${USG_ALGO:-acs-acl}",
              "--scenario", "${USG_SCENARIO:-1}", "--seed", "${USG_SEED:-0}",
              "--episodes", "${USG_EPISODES:-400}", "--out", "${USG_OUT:-/runs/cluster}",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs"]
    # The learner writes its final checkpoint on SIGTERM: give it the time.
    stop_grace_period: 60s

  commander:
    <<: *role
    command: ["commander", "--run", "cluster", "--log", "${USG_OUT:-/runs/cluster}/commander.jsonl",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs"]

  actor-0:
    <<: *actor
    command: ["actor", "--run", "cluster", "--id", "0", "--scenario", "${USG_SCENARIO:-1}",
              "--seed", "${USG_SEED:-0}", "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs:ro"]

  actor-1:
    <<: *actor
    command: ["actor", "--run", "cluster", "--id", "1", "--scenario", "${USG_SCENARIO:-1}",
              "--seed", "${USG_SEED:-0}", "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs:ro"]

  actor-2:
    <<: *actor
    command: ["actor", "--run", "cluster", "--id", "2", "--scenario", "${USG_SCENARIO:-1}",
              "--seed", "${USG_SEED:-0}", "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs:ro"]

  actor-3:
    <<: *actor
    command: ["actor", "--run", "cluster", "--id", "3", "--scenario", "${USG_SCENARIO:-1}",
              "--seed", "${USG_SEED:-0}", "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["../runs:/runs:ro"]
