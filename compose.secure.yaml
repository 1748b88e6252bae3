# Authentication and access control for compose.yaml: `swarm compose-run` adds this file
# (-f compose.yaml -f compose.secure.yaml) unless --insecure. GBP_SWARM_SECRETS is the run's
# private credentials folder, outside every folder a container mounts
# (coordinator/deploy/identities.py): the router gets the dictionary and the access rules,
# the coordinator its own credentials, and each agent waits for the credentials of its
# robot, which compose-run copies into that one container after `up`.

services:
  router:
    command: ["python", "-m", "coordinator.runtime.router", "--listen", "tcp/0.0.0.0:7447",
              "--users", "/secrets/users.txt", "--access", "/secrets/access.json"]
    volumes:
      - ${GBP_SWARM_SECRETS:?the run's credentials folder}/router:/secrets:ro

  coordinator:
    environment:
      SWARM_CREDENTIALS: /secrets/coordinator.json
      SWARM_PLACEMENT: /runs/${SWARM_RUN:-run}/placement.json
    volumes:
      - ${GBP_SWARM_SECRETS:?the run's credentials folder}/coordinator:/secrets:ro

  agent:
    environment:
      SWARM_CREDENTIALS: /tmp/gbp-credentials/robot.json
      SWARM_CREDENTIALS_WAIT: "300"
