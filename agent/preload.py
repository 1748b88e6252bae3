"""What the agents' fork server (:mod:`agent.forkserver`) holds before it forks: importing
this module limits BLAS to one thread (before numpy loads), imports everything an agent
runs and loads the cached kernels, once for all the agents forked from it."""

import os

from agent.envsettings import ONE_THREAD

os.environ.update(ONE_THREAD)

import agent.node  # noqa: E402, F401
from agent.warmup import main as _warm  # noqa: E402

_warm(quiet=True)
