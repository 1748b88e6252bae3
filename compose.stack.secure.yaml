# Authentication and access control for compose.stack.yaml: `swarm compose-run --engine
# swarm` adds this file (-c compose.stack.yaml -c compose.stack.secure.yaml) unless
# --insecure. GBP_SWARM_SECRETS is the run's private credentials folder
# (coordinator/deploy/identities.py). The router's dictionary and access rules and the
# coordinator's credentials become swarm secrets (encrypted in the swarm's store, mounted
# in memory under /run/secrets of their service's tasks only, removed with the stack). A
# stack cannot give each replica a secret of its own, so each agent waits for the
# credentials of its robot, which compose-run copies into that one task's container.
version: "3.8"

services:
  router:
    command: ["python", "-m", "coordinator.runtime.router", "--listen", "tcp/0.0.0.0:7447",
              "--users", "/run/secrets/users.txt", "--access", "/run/secrets/access.json"]
    secrets:
      - {source: router_users, target: users.txt, mode: 0400}
      - {source: router_access, target: access.json, mode: 0400}

  coordinator:
    environment:
      SWARM_CREDENTIALS: /run/secrets/coordinator.json
      SWARM_PLACEMENT: /runs/${SWARM_RUN:-run}/placement.json
    secrets:
      - {source: coordinator, target: coordinator.json, mode: 0400}

  agent:
    environment:
      SWARM_CREDENTIALS: /tmp/gbp-credentials/robot.json
      SWARM_CREDENTIALS_WAIT: "300"

secrets:
  router_users:
    file: ${GBP_SWARM_SECRETS:?the run's credentials folder}/router/users.txt
  router_access:
    file: ${GBP_SWARM_SECRETS:?the run's credentials folder}/router/access.json
  coordinator:
    file: ${GBP_SWARM_SECRETS:?the run's credentials folder}/coordinator/coordinator.json
