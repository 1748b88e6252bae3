# gbp-swarm for `docker stack deploy` (Docker swarm mode, one or many machines).
# All in one (a one-node swarm if there is none, credentials, run, logs, teardown):
#   swarm compose-run --engine swarm --robots 8 --steps 16 --iters 10
# By hand, without credentials:
#   docker swarm init                                   # once, on the manager
#   docker save gbp-swarm:latest | ssh NODE docker load # every node (no registry)
#   SWARM_ROBOTS=8 SWARM_RUN=run1 docker stack deploy -c compose.stack.yaml --resolve-image never gbp
#   docker service logs -f gbp_coordinator
#   docker stack rm gbp
#
# What differs from compose.yaml (see docs/compose.md, "Docker Swarm"): no
# depends_on (every program waits for the router itself, SWARM_ROUTER_TIMEOUT); replicas
# instead of --scale; an overlay network; the router by DNS (endpoint_mode: dnsrr); restart
# policies under deploy; ./runs must exist at the same path on every node (each node keeps
# the logs of its own containers).
# Check the file without a swarm: docker stack config -c compose.stack.yaml
version: "3.8"

x-swarm-env: &swarm-env
  SWARM_ROUTER: tcp/router:7447
  SWARM_RUN: ${SWARM_RUN:-run}
  SWARM_OUT: /runs
  SWARM_ROUTER_TIMEOUT: "300"
  RUST_LOG: ${RUST_LOG:-warn}

services:
  router:
    image: ${GBP_SWARM_IMAGE:-gbp-swarm:latest}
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
    deploy:
      replicas: 1
      restart_policy: {condition: any}
      # the name resolves to the task's own address: through the default virtual IP a
      # TCP connect to the router hung here (docs/compose.md, "Docker Swarm")
      endpoint_mode: dnsrr

  coordinator:
    image: ${GBP_SWARM_IMAGE:-gbp-swarm:latest}
    command: ["swarm", "coordinator"]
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
      SWARM_JOIN_TIMEOUT: ${SWARM_JOIN_TIMEOUT:-600}
      SWARM_REPORT_TIMEOUT:
    networks: [swarm]
    volumes:
      - ${GBP_SWARM_RUNS:-./runs}:/runs
      - ${GBP_SWARM_FAULTS:-./faults}:/faults:ro
      - /var/run/docker.sock:/var/run/docker.sock   # reaches the containers of its own node only
    healthcheck:
      test: ["CMD-SHELL", "test -s /runs/$${SWARM_RUN}/coordinator.jsonl"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    deploy:
      replicas: 1
      restart_policy: {condition: none}   # a run is one-shot

  agent:
    image: ${GBP_SWARM_IMAGE:-gbp-swarm:latest}
    command: ["swarm-agent"]
    environment:
      <<: *swarm-env
      SWARM_JOURNAL_DIR: /journal
      SWARM_HEALTH_FILE: /tmp/swarm-agent.health
      SWARM_PROCESSES:          # robots per task (compose-run --agents-per-container)
    cap_add: [NET_ADMIN]        # honoured by stack deploy from Docker 20.10 on
    networks: [swarm]
    volumes:
      - ${GBP_SWARM_RUNS:-./runs}:/runs
      - /journal                # per container; see docs/compose.md for journals across task restarts
    healthcheck:
      test: ["CMD-SHELL", "test -n \"$$(find /tmp/swarm-agent.health -newermt '-60 seconds' 2>/dev/null)\""]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    deploy:
      replicas: ${SWARM_ROBOTS:-8}
      restart_policy: {condition: none}   # faults decide who restarts, not the orchestrator

networks:
  swarm:
    driver: overlay
    attachable: true
