"""The runner: what the ``twin`` command does with the model core, the FMUs, the master and the logs.

Subpackages, by concern (each module docstring says what it owns):

- ``files``      user files in and out: identification data and its row checks, CSV tables, output files;
- ``experiment`` the experiment engine: scenarios and limits, table files, the twin session on the FMUs, runs,
                 the campaign, identification, faults, reports and figures, log set-up, the analysis command;
- ``logtools``   reading a run's log back: log data access, the audit and its re-execution, the replay scene;
- ``field``      the twin beside a real table: identified models, commands, validate, shadow (and --follow);
- ``live``       live Rerun streams of runs and shadows;
- ``opcua``      the twin on the table's network over OPC UA: live shadow, server, stand-in table;
- ``sweep``      many campaigns on Dask distributed.

Imports point one way: files <- experiment <- logtools <- field <- live, field <- opcua, and sweep <- experiment;
nothing here imports ``twin.cli`` (tests/test_layout.py enforces it).
"""
