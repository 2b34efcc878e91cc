"""The user's cache folder: ``$XDG_CACHE_HOME/hltst-twin``, default ``~/.cache/hltst-twin``.

twin keeps there what it makes on demand and can make again (the FMUs and HLTST.ssp that runs build:
``twin.runner.session.fmu_cache``), so that a command writes in the working folder only what it documents.
A relative ``XDG_CACHE_HOME`` is ignored, as the XDG base directory specification says (it would put the cache
in whatever folder twin is started in). ``unusable`` turns an OSError while writing the cache (a full disk, a
read-only or foreign folder) into a ``CacheError``: one sentence naming the folder and how to choose another.
"""
from __future__ import annotations

import errno
from pathlib import Path
from ...errors import RunError
from ...fmu.common import user_cache_folder


class CacheError(RunError):
    """The cache folder cannot be used: the message names it and says how to choose another (exit 1)."""


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/hltst-twin`` when XDG_CACHE_HOME is an absolute path, else ``~/.cache/hltst-twin``
    (``twin.fmu.common.user_cache_folder``, which the FMU loaders' cache uses too)."""
    root = user_cache_folder()
    if root is None:
        raise CacheError("no cache folder: HOME is not set and this user has no home folder; set XDG_CACHE_HOME "
                         "to a writable folder (twin caches into $XDG_CACHE_HOME/hltst-twin)")
    return root


def unusable(exc: OSError, what: str) -> CacheError:
    """The CacheError for ``exc``, raised while writing ``what`` (e.g. "the FMU build") into the cache."""
    root = cache_root()
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        reason = "no space left on device"
    elif exc.errno == errno.EROFS:
        reason = "read-only file system"
    else:
        reason = exc.strerror or str(exc)
    where = f"{exc.filename}: " if exc.filename else ""
    return CacheError(f"cannot write {what} into the cache folder {root} ({where}{reason}); free space there or "
                      f"choose another cache folder with XDG_CACHE_HOME=/some/folder (twin caches into "
                      f"$XDG_CACHE_HOME/hltst-twin)")
