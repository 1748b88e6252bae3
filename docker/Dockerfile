# The gbp-swarm image: router, coordinator and agents all run from it.
#
# Built by docker/build-image.sh, whose build context holds only:
#   wheels/           every dependency's wheel (cp311, manylinux), resolved for gbp-swarm[lm]
#   project/          the project's own wheel (gbp_swarm-*.whl)
#   constraints.txt   the project's pinned versions
# Nothing is fetched from PyPI during the build (pip --no-index). The dependencies and the
# project go in separate layers, so a change of the project's code rebuilds in seconds.
#
# BASE is either an official Python image (the default, where a registry is reachable),
# or a Debian bookworm root filesystem made by debootstrap and `docker import`ed, which has
# python3 + python3-venv + iproute2 + iptables (see build-image.sh --offline-base). Both get a venv at
# /opt/venv on PATH, so the rest is the same. Works with the classic builder and BuildKit.
ARG BASE=python:3.11-slim

# ---- stage 1: the dependencies in /opt/venv (the wheels stay out of the final image)
FROM ${BASE} AS deps
LABEL gbp-swarm.build=deps
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    LANG=C.UTF-8
COPY constraints.txt /wheels/constraints.txt
COPY wheels/ /wheels/
RUN set -eu; \
    python3 -m venv /opt/venv; \
    pip install --no-index --find-links /wheels -c /wheels/constraints.txt /wheels/*.whl; \
    python -c "import zenoh, numpy, scipy, numba, gtsam, pydantic, msgpack"

# ---- stage 2: the runtime image
FROM ${BASE}
ARG DEBIAN_FRONTEND=noninteractive
# iproute2 gives `tc` (qdiscs such as netem, tbf) and `ip`; iptables gives random packet
# drops (`-m statistic`) where the kernel has no netem. The debootstrap base has both,
# python:slim needs them installed.
RUN set -eu; \
    if ! command -v tc >/dev/null 2>&1 || ! command -v iptables >/dev/null 2>&1; then \
        apt-get update; \
        apt-get install -y --no-install-recommends iproute2 iptables; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    tc -V; iptables --version
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    VIRTUAL_ENV=/opt/venv \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/var/cache/gbp-swarm/numba
WORKDIR /runs
LABEL org.opencontainers.image.title="gbp-swarm" \
      org.opencontainers.image.description="GBP multi-robot localisation and calibration: Zenoh swarm emulator (router, coordinator, agents)"
# One robot by default; compose gives each service its own command.
CMD ["swarm-agent"]
COPY --from=deps /opt/venv /opt/venv
# The project itself, on top: gbp-swarm[lm] must now be complete (pip check). Then compile
# the estimator's numba kernels (agent/kernels/) once, here, into the shared cache folder,
# so that N agents start warm instead of compiling N times: agent.kernels.CACHE_DIR,
# $NUMBA_CACHE_DIR/gbp-kernels-<hash of agent/kernels/*.py>, checked to be filled. The
# folder stays writable for any user.
COPY project/ /tmp/project/
RUN set -eu; \
    PIP_DISABLE_PIP_VERSION_CHECK=1 pip install --no-cache-dir --no-index --no-deps /tmp/project/*.whl; \
    rm -rf /tmp/project; \
    pip check; \
    python -c "import zenoh, numpy, gtsam, agent, coordinator, protocol"; \
    mkdir -p "$NUMBA_CACHE_DIR" /journal; \
    python -m agent.warmup; \
    python -c "import os, agent.kernels as k; d = k.CACHE_DIR; \
assert d.startswith(os.environ['NUMBA_CACHE_DIR'] + '/') and any(os.scandir(d)), d; print('warm:', d)"; \
    chmod -R a+rwX /var/cache/gbp-swarm /runs /journal
