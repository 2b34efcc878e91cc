"""hltst-twin: a digital twin of a heavy-load longitudinal and transversal swing table, as FMI co-simulation FMUs."""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version as _version

try:
    #: The installed distribution's version (pyproject.toml); "0+unknown" for a tree that is not installed.
    __version__ = _version("hltst-twin")
except PackageNotFoundError:  # pragma: no cover - a bare source tree on PYTHONPATH
    __version__ = "0+unknown"
