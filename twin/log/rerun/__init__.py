"""Rerun recordings of the logs: a finished log streamed into a recording (``replay``), a running co-simulation
sent to a viewer as it goes (``live``), and the ``.rrd`` file written whole or not at all (``rrd_file``). The only
part of ``twin.log`` that imports rerun-sdk; it reads logs through ``twin.log``'s readers. Knows MCAP and Rerun,
nothing of the table."""
