"""The runner: what the ``twin`` command does with the model core, the FMUs, the master and the logs.

Subpackages, by concern (each module docstring says what it owns):

- ``inputs``      what a user hands in, checked before any FMU loads (writes nothing): scenarios, limits, table
                  files, faults, identification data, CSV tables;
- ``session``     the HLTST system on our master: the session, the FMUs built on demand, the user's cache folder,
                  missing dependencies;
- ``outputs``     what a run states and writes: metrics, report and figures, the audit's claims, the log's set-up,
                  CSV files;
- ``experiments`` the experiments on a session and the commands that run them: campaign, a scenario end to end
                  (``run``), a trajectory through HLTST.fmu, ``twin identify``, ``twin analyze``;
- ``logtools``    reading a run's log back: log data access, the audit and its re-execution, the replay scene;
- ``field``       the twin beside a real table: identified models, commands, validate, shadow (and --follow);
- ``live``        live Rerun streams of runs and shadows;
- ``opcua``       the twin on the table's network over OPC UA: live shadow, server, stand-in table;
- ``sweep``       many campaigns on Dask distributed.

Imports point one way: inputs <- session, outputs <- experiments <- logtools <- field <- live, field <- opcua, and
experiments <- sweep (session and outputs import nothing of each other); nothing here imports ``twin.cli``
(tests/test_layout.py enforces it).
"""
