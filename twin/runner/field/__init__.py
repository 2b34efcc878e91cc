"""The twin beside a real table: identified models, controller set points (``twin commands``), validation of
measured poses, the shadow of a record (offline and ``--follow``) and its replay. May import
``runner.logtools`` and the packages below it (``experiments``, ``outputs``, ``session``, ``inputs``)."""
