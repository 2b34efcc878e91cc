"""hltst-twin: a digital twin of a heavy-load longitudinal and transversal swing table, as FMI co-simulation FMUs."""
from __future__ import annotations


def __getattr__(name: str):
    """``twin.__version__``: the installed distribution's version (pyproject.toml), "0+unknown" for a tree that is
    not installed; looked up on first use (reading the distributions' metadata costs ~30 ms, which every process
    that imports twin would otherwise pay)."""
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("hltst-twin")
    except PackageNotFoundError:  # pragma: no cover - a bare source tree on PYTHONPATH
        value = "0+unknown"
    globals()["__version__"] = value
    return value
