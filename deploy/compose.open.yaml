# The open bus, by explicit choice: plain TCP, no certificates, no access control. Any
# process that reaches the router's port has every right on the bus, so use it only on a
# machine and network you trust (a laptop, a throwaway VM).
#
#   docker-compose -f deploy/compose.yaml -f deploy/compose.open.yaml up -d --scale actor=4
#
# Each command below replaces the closed one of deploy/compose.yaml (Compose replaces a
# service's `command` and `healthcheck` whole); the `certs` service still runs but nothing
# mounts what it makes.

services:
  router:
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--role", "router",
             "--mode", "client", "--connect", "tcp/127.0.0.1:7447", "--connect-timeout", "3"]

  learner:
    command: ["learner", "--run", "${USG_RUN:-cluster}", "--algo", "${USG_ALGO:-acs-acl}",
              "--scenario", "${USG_SCENARIO:-1}", "--seed", "${USG_SEED:-0}",
              "--episodes", "${USG_EPISODES:-400}", "--out", "/runs/${USG_RUN:-cluster}",
              "--config", "${USG_CONFIG:-/dev/null}",
              "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "learner", "--wait", "2", "--mode", "client", "--connect", "tcp/router:7447"]

  commander:
    command: ["commander", "--run", "${USG_RUN:-cluster}",
              "--log", "/runs/${USG_RUN:-cluster}/commander.jsonl",
              "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "commander", "--wait", "2", "--mode", "client", "--connect", "tcp/router:7447"]

  actor:
    command: ["actor", "--run", "${USG_RUN:-cluster}", "--id", "auto",
              "--scenario", "${USG_SCENARIO:-1}", "--seed", "${USG_SEED:-0}",
              "--ask-learned", "--oracle-truth",
              "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/usg", "alive", "--run", "${USG_RUN:-cluster}",
             "--role", "actor", "--id", "auto", "--wait", "2",
             "--mode", "client", "--connect", "tcp/router:7447"]

  monitor:
    command: ["monitor", "--run", "${USG_RUN:-cluster}", "--mode", "client", "--connect", "tcp/router:7447"]
