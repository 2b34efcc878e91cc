"""Reading a run back from its log: log data access, the audit (every claim recomputed) and the re-execution
of the attached FMUs, the Rerun replay scene. May import ``runner.experiments`` and the packages
below it (``outputs``, ``session``, ``inputs``)."""
