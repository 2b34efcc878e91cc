"""The FMUs and HLTST.ssp that runs need, built on demand into the user's cache folder.

``ensure_fmus()`` returns a build of the current sources by the current interpreter, in
``<cache>/fmu/fmi<N>-<key>/`` (``<cache>``: ``twin.runner.session.cache``, ``$XDG_CACHE_HOME/hltst-twin``), where
``key`` hashes everything the build depends on (``source_hash``): the FMU slaves, the model core copied into
each FMU, the build code and the native loader's sources, the interpreter each FMU records
(``resources/hltst_python.txt``) and the FMI version. A run's table (``--table FILE``) is not part of it: the
table reaches the FMUs as parameters (``TwinSession``), the on-demand SSP holds the built-in table's bindings.

- Atomic: ``build_into`` builds in a temporary folder and renames each file into place; the stamp
  (``.source-hash``, the whole key) is written last, so a folder without it is not (yet) a build.
- Shared: under the folder's build lock (``twin.fmu.build.build_lock``), of two processes that need the same
  build one makes it and the other waits and reuses it.
- Stale builds (other sources, another interpreter) are never reused: they have another key. A process holds a
  shared lock on the build it uses until it exits; after a new build, builds of other keys unused for
  ``PRUNE_AFTER_S`` and held by no process are removed.
- A read-only cache that holds a current build works (nothing is written); one without, or a full one, is a
  ``CacheError`` naming the folder and XDG_CACHE_HOME.

``ensure_fmus(build_dir)`` uses ``build_dir`` itself instead (one build, replaced in place when stale).
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import time
from pathlib import Path

from ...fmu.build import LOCK_NAME, build_into, build_lock
from ...fmu.common import CORE, CORE_MODULES, FMU_SRC, PACKAGE
from ...fmu.native import NATIVE_SOURCES, python_record
from ...log.atomic import write_atomic
from .cache import CacheError, cache_root, unusable

STAMP = ".source-hash"
NAMES = ("SwingTable", "Compensator", "HydraulicCylinder", "HLTST")
#: builds of other keys unused (their stamp not touched) for this long are removed after a new build [s]
PRUNE_AFTER_S = 86400.0
#: a use refreshes the stamp's time at most this often [s] (a read-only cache: never)
TOUCH_EVERY_S = 3600.0
_BUILD_NAME = re.compile(r"fmi[23]-[0-9a-f]{16}")
#: build folder -> the descriptor of its lock file, held shared by this process until it exits
_HELD: dict[Path, int] = {}


def source_hash() -> str:
    """What a build depends on: its sources and the interpreter it records (``python_record``), so a build made
    by another Python (the system's, a venv's) is rebuilt rather than reused with the other's record."""
    h = hashlib.sha256()
    for f in sorted(FMU_SRC.glob("*.py")) + [CORE / m for m in CORE_MODULES] + \
            sorted((PACKAGE / "fmu").glob("*.py")) + list(NATIVE_SOURCES):
        h.update(f.name.encode() + f.read_bytes())
    h.update(b"python\0" + python_record())
    return h.hexdigest()


def build_folder(fmi: int = 2) -> Path:
    """The cache folder of the build ``ensure_fmus(fmi=fmi)`` uses (it need not exist yet)."""
    want = _want(fmi)
    return cache_root() / "fmu" / f"fmi{fmi}-{hashlib.sha256(want.encode()).hexdigest()[:16]}"


def _want(fmi: int) -> str:
    return source_hash() + ("\nfmi 3" if fmi == 3 else "")


def _paths(folder: Path) -> dict[str, Path]:
    return {n: folder / (f"{n}.ssp" if n == "HLTST" else f"{n}.fmu") for n in NAMES}


def _current(folder: Path, want: str) -> bool:
    """The stamp is written last, after every file is in place."""
    stamp = folder / STAMP
    try:
        return stamp.read_text(encoding="utf-8") == want and all(p.exists() for p in _paths(folder).values())
    except OSError:   # no stamp, no folder
        return False


def _build_locked(folder: Path, want: str, fmi: int) -> None:
    with build_lock(folder):
        if _current(folder, want):  # another process built the same sources while this one waited
            return
        build_into(folder, None, fmi=fmi)
        write_atomic(folder / STAMP, want)


def ensure_fmus(build_dir: Path | None = None, fmi: int = 2) -> dict[str, Path]:
    """Paths (name -> file) of the FMUs and HLTST.ssp built from the current sources by this interpreter, for FMI
    version ``fmi`` (2 or 3): the cache's build (made first when missing), or ``build_dir``'s (built there when
    it does not hold a build of the current sources). Raises CacheError when the cache cannot be written."""
    if fmi not in (2, 3):
        raise ValueError(f"FMI version must be 2 or 3, got {fmi!r}")
    want = _want(fmi)
    if build_dir is not None:
        folder = Path(build_dir).resolve()
        if not _current(folder, want):  # no lock needed when current (a read-only folder with a build works)
            _build_locked(folder, want, fmi)
        return _paths(folder)
    folder = build_folder(fmi)
    try:
        for _ in range(3):   # a build removed between its making and its use (never in practice) is made again
            if _use(folder, want):
                return _paths(folder)
            _build_locked(folder, want, fmi)
            try:
                prune(folder.parent, keep=folder)
            except OSError:   # housekeeping only: a build that is there is not lost over it
                pass
    except OSError as exc:
        raise unusable(exc, "the FMU build") from None
    raise CacheError(f"the FMU build in {folder} was removed three times while this process was starting to use "
                     f"it; is another program clearing the cache folder {cache_root()}?")


def _use(folder: Path, want: str) -> bool:
    """Hold a shared lock on ``folder``'s build for the rest of this process, if it is a current build (so
    ``prune`` leaves it alone); False when it is not (missing, incomplete, or removed meanwhile)."""
    if folder in _HELD:
        return _current(folder, want)
    lock = folder / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDONLY)
    except FileNotFoundError:  # no build yet, or one made without the lock (copied in): used as it is
        return _current(folder, want)
    except OSError:   # a lock this user cannot read
        return _current(folder, want)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)   # waits only while a build or a prune of this folder holds it
        held, now = os.fstat(fd), os.stat(lock)
        if (held.st_dev, held.st_ino) != (now.st_dev, now.st_ino) or not _current(folder, want):
            os.close(fd)   # pruned while waiting, or still to be built
            return False
    except OSError:
        os.close(fd)
        return False
    _HELD[folder] = fd
    stamp = folder / STAMP
    try:
        if time.time() - stamp.stat().st_mtime > TOUCH_EVERY_S:
            os.utime(stamp)   # "last used", for prune
    except OSError:
        pass   # a read-only cache
    return True


def prune(parent: Path, keep: Path, now: float | None = None) -> list[str]:
    """Remove the builds in ``parent`` other than ``keep`` whose stamp is older than PRUNE_AFTER_S and whose lock
    no process holds; returns the names removed. A folder is first renamed (``.trash-…``), then deleted."""
    now = time.time() if now is None else now
    removed = []
    for d in sorted(parent.iterdir()):
        if d.name.startswith(".trash-") and d.is_dir():   # a prune interrupted before its deletion
            shutil.rmtree(d, ignore_errors=True)
            continue
        if d == keep or not _BUILD_NAME.fullmatch(d.name) or not d.is_dir():
            continue
        try:
            stamp = d / STAMP
            last = (stamp if stamp.exists() else d).stat().st_mtime
        except OSError:
            continue
        if now - last < PRUNE_AFTER_S:
            continue
        try:
            fd = os.open(d / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            trash = parent / f".trash-{d.name}-{os.getpid()}"
            os.rename(d, trash)
        except OSError:   # in use (BlockingIOError), or gone
            continue
        finally:
            os.close(fd)
        shutil.rmtree(trash, ignore_errors=True)
        removed.append(d.name)
    return removed
