"""Sweeps: many manufactured tables, one campaign each, on Dask distributed. May import ``runner.experiments``
and the packages below it (``outputs``, ``session``, ``inputs``)."""
