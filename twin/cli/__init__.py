"""The ``twin`` command: the parser and ``main()`` (``twin.cli.main``), one module per command group (experiments:
analyze, identify, design; runs: run, campaign; logs: verify, audit, replay, keygen; sweep: sweep, bench; fmu: fmu
build; field: commands, validate, shadow; opcua: serve, rehearse, shadow --opcua) and the options several of them
share (``twin.cli.options``). The work is in the library (``twin.runner``, ``twin.log``, ``twin.fmu``)."""
from .main import build_parser, main

__all__ = ["build_parser", "main"]
