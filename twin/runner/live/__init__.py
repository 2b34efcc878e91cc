"""Live Rerun streams of a run or a shadow while it goes on (``--live``, ``--serve``, ``--connect``). May import
every other runner subpackage but ``sweep``."""
