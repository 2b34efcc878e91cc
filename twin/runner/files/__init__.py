"""User files in and out: identification data (CSV/MCAP rows and their range checks), CSV tables with bounds,
atomically written output files; and the user's environment: what a missing dependency is called
(``dependencies``). Imports nothing of the other runner subpackages."""
