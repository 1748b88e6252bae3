"""Loaders for real-world datasets (UTIAS MR.CLAM, :mod:`coordinator.datasets.mrclam`)."""
