# gbp-swarm across two sites: two networks, each with its own Zenoh router, the routers
# connected over a third network (the "backbone"), the agents split across the sites.
# Stands for two machines (or two radio cells) whose routers talk over a WAN link.
#
#   SWARM_ROBOTS=8 docker compose -f compose.two-sites.yaml up --scale agent_a=4 --scale agent_b=4
#   swarm compose-run --sites 2 --robots 8 ...            # the same, all in one
#
# swarm compose-run adds compose.two-sites.secure.yaml (unless --insecure): every session
# authenticated, the run's access rules at both routers, and the link between the routers
# over mutual TLS.
#
# router_a listens on site_a and the backbone; router_b on site_b and the backbone and
# connects to router_a (retried until it answers). The coordinator sits on site A; robots on
# site B reach it only through the two routers. Settings and mounts as in compose.yaml.

x-swarm-env: &swarm-env
  SWARM_RUN: ${SWARM_RUN:-run}
  SWARM_OUT: /runs
  RUST_LOG: ${RUST_LOG:-warn}

x-image: &image ${GBP_SWARM_IMAGE:-gbp-swarm:latest}

x-router-health: &router-health
  test: ["CMD", "python", "-m", "coordinator.runtime.router", "--health", "--endpoint", "tcp/127.0.0.1:7447"]
  interval: 2s
  timeout: 3s
  retries: 15
  start_period: 5s

x-agent: &agent
  image: *image
  command: ["swarm-agent"]
  cap_add: [NET_ADMIN]
  extra_hosts: ["host.docker.internal:host-gateway"]
  volumes:
    - ${GBP_SWARM_RUNS:-./runs}:/runs
    - /journal
  healthcheck:
    test: ["CMD-SHELL", "test -n \"$$(find /tmp/swarm-agent.health -newermt '-60 seconds' 2>/dev/null)\""]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 60s

services:
  router_a:
    image: *image
    command: ["python", "-m", "coordinator.runtime.router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      RUST_LOG: ${RUST_LOG:-warn}
    networks:
      site_a: {}
      backbone:
        aliases: [router-a]  # the name in its certificate (compose.two-sites.secure.yaml)
    healthcheck: *router-health
    init: true              # the router a child of an init: a crash of it restarts the container
    restart: unless-stopped

  router_b:
    image: *image
    command: ["python", "-m", "coordinator.runtime.router", "--listen", "tcp/0.0.0.0:7447",
              "--connect", "tcp/router_a:7447"]
    environment:
      RUST_LOG: ${RUST_LOG:-warn}
    networks:
      site_b: {}
      backbone:
        aliases: [router-b]
    healthcheck: *router-health
    init: true              # the router a child of an init: a crash of it restarts the container
    restart: unless-stopped

  coordinator:
    image: *image
    command: ["swarm", "coordinator"]
    init: true              # a crash of the coordinator restarts the container (not docker kill)
    restart: on-failure:3   # ... which resumes the run from its journal (SWARM_RESUME)
    environment:
      <<: *swarm-env
      SWARM_ROUTER: tcp/router_a:7447
      SWARM_ROBOTS: ${SWARM_ROBOTS:-8}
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
      SWARM_RERUN_CONNECT:
      SWARM_RERUN_SAVE:
      SWARM_RESUME: ${SWARM_RESUME:-1}  # a restarted coordinator goes on from its journal
    networks: [site_a]
    extra_hosts: ["host.docker.internal:host-gateway"]
    volumes:
      - ${GBP_SWARM_RUNS:-./runs}:/runs
      - ${GBP_SWARM_FAULTS:-./faults}:/faults:ro
      - /var/run/docker.sock:/var/run/docker.sock
    healthcheck:
      test: ["CMD-SHELL", "test -s /runs/$${SWARM_RUN}/coordinator.jsonl"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      router_a:
        condition: service_healthy

  agent_a:
    <<: *agent
    environment:
      <<: *swarm-env
      SWARM_ROUTER: tcp/router_a:7447
      SWARM_JOURNAL_DIR: /journal
      SWARM_HEALTH_FILE: /tmp/swarm-agent.health
      SWARM_BATCH_TIMEOUT:
      SWARM_PROCESSES:        # robots per container (swarm compose-run --agents-per-container)
    networks: [site_a]
    depends_on:
      router_a:
        condition: service_healthy

  agent_b:
    <<: *agent
    environment:
      <<: *swarm-env
      SWARM_ROUTER: tcp/router_b:7447
      SWARM_JOURNAL_DIR: /journal
      SWARM_HEALTH_FILE: /tmp/swarm-agent.health
      SWARM_BATCH_TIMEOUT:
      SWARM_PROCESSES:        # robots per container (swarm compose-run --agents-per-container)
    networks: [site_b]
    depends_on:
      router_b:
        condition: service_healthy

networks:
  site_a:
    driver: bridge
  site_b:
    driver: bridge
  backbone:
    driver: bridge
