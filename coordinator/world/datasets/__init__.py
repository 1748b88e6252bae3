"""Loaders for real-world datasets (UTIAS MR.CLAM, :mod:`coordinator.world.datasets.mrclam`)."""
