"""What a run leaves for other tools: trajectory files, recordings and live views, each an
:class:`~coordinator.runs.observe.Observer` of the run."""
