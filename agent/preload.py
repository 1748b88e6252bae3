"""What the agents' fork server (:mod:`agent.forkserver`) holds before it forks: importing
this module limits BLAS to one thread (before numpy loads), imports everything an agent
runs and loads the cached kernels, once for all the agents forked from it."""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import agent.node  # noqa: E402, F401
import agent.robot_planar  # noqa: E402, F401
from agent.warmup import main as _warm  # noqa: E402

_warm(quiet=True)
