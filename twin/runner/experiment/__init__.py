"""The experiment engine: scenarios and their limits, table description files, the twin session on the FMUs,
runs, the campaign, identification, faults, the report and its figures, log set-up, the analysis command.
May import ``runner.files`` (and the core, cosim, fmu and log packages)."""
