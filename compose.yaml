# gbp-swarm emulator: one Zenoh router, one coordinator, N identical robots.
#
#   docker/build-image.sh                                  # builds gbp-swarm:latest
#   SWARM_ROBOTS=8 docker compose up --scale agent=8       # or docker-compose (v1)
#   docker compose down -v                                 # -v: the agents' journals too
#
# or, all in one (build, up, wait, collect, report, down):
#   swarm compose-run --robots 8 --steps 16 --iters 10 --faults faults/example.yaml
#
# Agents are identical replicas (the coordinator assigns robot ids on join), so they have
# no container_name and publish no ports: --scale agent=N just works. Everything meets on
# the project's own network through the router (no multicast scouting).
#
# Settings: every option of `swarm coordinator` is an environment variable (SWARM_ROBOTS,
# SWARM_STEPS, SWARM_ITERS, SWARM_SEED, SWARM_COMM_LOSS, SWARM_FAULTS, ... see docs/compose.md);
# those set in the shell are passed on, those unset take the program's default. An unknown
# SWARM_* variable or a bad value stops the container at start, naming it.
#
# Host-side variables (not seen by the programs):
#   GBP_SWARM_IMAGE   image (default gbp-swarm:latest)
#   GBP_SWARM_RUNS    host folder mounted at /runs (default ./runs): the coordinator writes
#                     runs/<SWARM_RUN>/{coordinator.jsonl,results.json,estimates.npz}, each
#                     agent runs/<SWARM_RUN>/logs/agent-<id>.jsonl
#   GBP_SWARM_FAULTS  host folder mounted read-only at /faults (default ./faults), so that
#                     SWARM_FAULTS=/faults/example.yaml names a schedule in it
#
# Faults: the coordinator applies the schedule itself at step boundaries. Partitions and
# channel-layer loss/delay are its channel model; pause/kill/restart and kernel-layer loss
# go through the Docker Engine API (hence the socket below) and, inside each agent's
# network namespace, iptables/netem (hence NET_ADMIN). See docs/compose.md for exactly what
# is real and what is emulated.

x-swarm-env: &swarm-env
  SWARM_ROUTER: tcp/router:7447
  SWARM_RUN: ${SWARM_RUN:-run}
  SWARM_OUT: /runs
  RUST_LOG: ${RUST_LOG:-warn}

x-image: &image ${GBP_SWARM_IMAGE:-gbp-swarm:latest}

services:
  router:
    image: *image
    command: ["python", "-m", "coordinator.runtime.router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      RUST_LOG: ${RUST_LOG:-warn}
    networks: [swarm]
    healthcheck:
      test: ["CMD", "python", "-m", "coordinator.runtime.router", "--health", "--endpoint", "tcp/127.0.0.1:7447"]
      interval: 2s
      timeout: 3s
      retries: 15
      start_period: 5s
    init: true              # the router a child of an init: a crash of it restarts the container
    restart: unless-stopped

  coordinator:
    image: *image
    command: ["swarm", "coordinator"]
    init: true              # a crash of the coordinator restarts the container (not docker kill)
    restart: on-failure:3   # ... which resumes the run from its journal (SWARM_RESUME)
    environment:
      <<: *swarm-env
      SWARM_ROBOTS: ${SWARM_ROBOTS:-8}
      # passed on when set in the shell, else the coordinator's defaults
      SWARM_STEPS:
      SWARM_ITERS:
      SWARM_SEED:
      SWARM_CALIB:
      SWARM_ROBUST:
      SWARM_DROPOUT:
      SWARM_OUTLIERS:
      SWARM_LAMBDA_MAX:
      SWARM_PAPER_LAMBDA:
      SWARM_COMM_RANGE:
      SWARM_COMM_LOSS:
      SWARM_PARTITIONS:
      SWARM_PATH_LOSS:
      SWARM_SENSOR:
      SWARM_WINDOW:
      SWARM_WINDOW_PRIOR:
      SWARM_FAULTS:
      SWARM_FAULT_BACKEND:
      SWARM_RUN_MODE:
      SWARM_RATE:
      SWARM_JOIN_TIMEOUT:
      SWARM_REPORT_TIMEOUT:
      SWARM_RERUN_CONNECT:    # the live view (docs/design/view.md)
      SWARM_RERUN_SAVE:
      SWARM_RESUME: ${SWARM_RESUME:-1}  # a restarted coordinator goes on from its journal
    networks: [swarm]
    extra_hosts: ["host.docker.internal:host-gateway"]   # a viewer on the host (--rerun)
    volumes:
      - ${GBP_SWARM_RUNS:-./runs}:/runs
      - ${GBP_SWARM_FAULTS:-./faults}:/faults:ro
      - /var/run/docker.sock:/var/run/docker.sock   # pause/kill/restart robots, iptables in them
    healthcheck:
      test: ["CMD-SHELL", "test -s /runs/$${SWARM_RUN}/coordinator.jsonl"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy

  agent:
    image: *image
    command: ["swarm-agent"]
    environment:
      <<: *swarm-env
      SWARM_JOURNAL_DIR: /journal
      SWARM_HEALTH_FILE: /tmp/swarm-agent.health
      SWARM_BATCH_TIMEOUT:
      SWARM_PROCESSES:        # robots per container (swarm compose-run --agents-per-container)
    cap_add:
      - NET_ADMIN     # netem/iptables inside the robot's own network namespace
    networks: [swarm]
    extra_hosts: ["host.docker.internal:host-gateway"]
    volumes:
      - ${GBP_SWARM_RUNS:-./runs}:/runs
      - /journal      # anonymous, one per container: a restarted container finds its journal
    healthcheck:      # the agent's main loop touches the file at least every few seconds
      test: ["CMD-SHELL", "test -n \"$$(find /tmp/swarm-agent.health -newermt '-60 seconds' 2>/dev/null)\""]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    depends_on:
      router:
        condition: service_healthy

networks:
  swarm:
    driver: bridge
