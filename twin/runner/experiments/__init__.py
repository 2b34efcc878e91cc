"""The experiments and the commands that run them: identification, uniform-design validation, trajectory and
campaign on a session (``campaign``), a scenario end to end (``run``: run folder, FMUs, sessions, report, log),
a trajectory through HLTST.fmu (``system_run``), ``twin identify`` and ``twin analyze``. May import
``runner.inputs``, ``runner.session`` and ``runner.outputs``."""
