"""The HLTST system on our master: the session (one co-simulation of HLTST.ssp with one controller, its moves and
settled reads, its fault reactions), the FMUs it runs, built on demand into the user's cache folder, and what a
missing package is called. May import ``runner.inputs``."""
