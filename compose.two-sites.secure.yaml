# Authentication, access control and TLS for compose.two-sites.yaml: `swarm compose-run
# --sites 2` adds this file unless --insecure (as compose.secure.yaml for compose.yaml).
# GBP_SWARM_SECRETS is the run's private credentials folder (coordinator/deploy/identities.py).
#
# Each router checks its own site's clients against the run's dictionary and enforces the
# run's access rules; the routers talk over tls/ on the backbone, each showing a certificate
# of the run's authority whose common name (router-a, router-b) the rules of the other one
# name (protocol/access.py, router_rules). router_b also authenticates to router_a as
# router-b. Agents and the coordinator stay on their site's network, over tcp/.

services:
  router_a:
    command: ["python", "-m", "coordinator.runtime.router",
              "--listen", "tcp/0.0.0.0:7447", "--listen", "tls/0.0.0.0:7448",
              "--users", "/secrets/users.txt", "--access", "/secrets/access.json",
              "--tls-ca", "/secrets/ca.pem", "--tls-cert", "/secrets/router-a.pem",
              "--tls-key", "/secrets/router-a.key"]
    volumes:
      - ${GBP_SWARM_SECRETS:?the run's credentials folder}/router_a:/secrets:ro

  router_b:
    command: ["python", "-m", "coordinator.runtime.router",
              "--listen", "tcp/0.0.0.0:7447", "--connect", "tls/router-a:7448",
              "--users", "/secrets/users.txt", "--access", "/secrets/access.json",
              "--credentials", "/secrets/router-b.json",
              "--tls-ca", "/secrets/ca.pem", "--tls-cert", "/secrets/router-b.pem",
              "--tls-key", "/secrets/router-b.key"]
    volumes:
      - ${GBP_SWARM_SECRETS:?the run's credentials folder}/router_b:/secrets:ro

  coordinator:
    environment:
      SWARM_CREDENTIALS: /secrets/coordinator.json
      SWARM_PLACEMENT: /runs/${SWARM_RUN:-run}/placement.json
    volumes:
      - ${GBP_SWARM_SECRETS:?the run's credentials folder}/coordinator:/secrets:ro

  agent_a:
    environment:
      SWARM_CREDENTIALS: /tmp/gbp-credentials/robot.json
      SWARM_CREDENTIALS_WAIT: "300"

  agent_b:
    environment:
      SWARM_CREDENTIALS: /tmp/gbp-credentials/robot.json
      SWARM_CREDENTIALS_WAIT: "300"
