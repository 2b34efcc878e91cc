"""Sweeps: many manufactured tables, one campaign each, on Dask distributed. May import ``runner.experiment``
and ``runner.files``."""
