"""The twin beside a real table: identified models, controller set points (``twin commands``), validation of
measured poses, the shadow of a record (offline and ``--follow``) and its replay. May import
``runner.logtools``, ``runner.experiment`` and ``runner.files``."""
