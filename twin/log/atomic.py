"""Atomic file writes and plain-language write failures: the one writer of every file twin makes (the run's own
MCAP log aside, which is written in place so that a killed run keeps its finished chunks).

A file is written under a temporary name next to its target (``.<name>.<pid>-<n>.tmp``), fsynced, renamed
into place and its folder fsynced (so that the rename itself survives a power cut), so a reader, a full disk, an
I/O error or a kill never leaves a half-written file under the final name: the target is the old one, absent, or
complete. ``exclusive=True`` never replaces an existing file (a hard
link fails on an existing name). On any error the temporary file is removed and the OSError names the target,
not its temporary twin; ``write_failure`` turns it into one sentence naming the file.

- ``write_atomic(path, data)``: bytes or text held in memory (JSON, Markdown, CSV, PNGs rendered into memory,
  keys);
- ``AtomicFile(path)``: a file written piece by piece (``write`` …, then ``commit()``, or ``abort()`` on any
  failure; also a context manager), e.g. a recovered MCAP log or a Rerun recording fed through a pipe;
- ``atomic_path(path)``: a context manager giving the temporary *name*, for a library that opens the file itself;
- ``move_durably(moves)``: finished files made elsewhere (a build's temporary folder) renamed into place, fsynced.
"""
from __future__ import annotations

import contextlib
import errno
import itertools
import os
from pathlib import Path

_COUNTER = itertools.count()


def _named(exc: OSError, tmp: Path, path: Path) -> OSError:
    """``exc`` naming ``path`` where it named nothing or the temporary file."""
    if exc.filename is None or str(exc.filename) == str(tmp):
        exc.filename = str(path)
        exc.filename2 = None
    return exc


class AtomicFile:
    """A new file ``path``, written under a temporary name in its folder and moved into place by ``commit``.

    ``mode``: the file's permission bits from its creation (e.g. 0o600 for a private key; default: 0o666 less
    the umask). Every OSError (of ``write``, ``commit``, the creation) names ``path``; after one, ``abort`` (or
    the context manager) removes the temporary file."""

    def __init__(self, path: Path, exclusive: bool = False, mode: int | None = None):
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}-{next(_COUNTER)}.tmp")
        self.exclusive = exclusive
        self.mode = mode
        self.bytes = 0
        try:
            self._fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                               0o666 if mode is None else mode)
        except OSError as exc:
            raise _named(exc, self.tmp, self.path) from None

    def write(self, data) -> int:
        """Write all of ``data`` (bytes-like); returns its length in bytes."""
        # views are released explicitly: ``data`` can be a view of a caller's reused buffer, which refuses to
        # change while any view of it is alive
        with memoryview(data) as whole, whole.cast("B") as view:
            total, done = view.nbytes, 0
            try:
                while done < total:
                    with view[done:] as rest:
                        done += os.write(self._fd, rest)
            except OSError as exc:
                raise _named(exc, self.tmp, self.path) from None
        self.bytes += total
        return total

    def tell(self) -> int:
        """Bytes written so far (the position: the file is only appended to)."""
        return self.bytes

    def flush(self) -> None:
        """Nothing to do: every ``write`` goes straight to the OS."""

    def commit(self) -> Path:
        """fsync, close, move into place and fsync the folder (``exclusive``: only if ``path`` does not exist,
        FileExistsError else); on an error the temporary file is removed and the OSError raised naming ``path``."""
        try:
            if self.mode is not None:
                os.fchmod(self._fd, self.mode)   # whatever the umask
            os.fsync(self._fd)
            fd, self._fd = self._fd, None
            os.close(fd)   # a network file system can report a failed write only here
            if self.exclusive:
                _link_new(self.tmp, self.path)
            else:
                os.replace(self.tmp, self.path)
            sync_folder(self.path.parent)
        except BaseException as exc:
            self.abort()
            if isinstance(exc, OSError):
                raise _named(exc, self.tmp, self.path) from None
            raise
        return self.path

    def abort(self) -> None:
        """Close and remove the temporary file (never raises)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            self.tmp.unlink()

    def __enter__(self) -> AtomicFile:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.commit()
        else:
            self.abort()
            if isinstance(exc, OSError):
                _named(exc, self.tmp, self.path)


def move_durably(moves: list[tuple[Path, Path]]) -> None:
    """Rename each finished file ``src`` to ``dst`` (``[(src, dst), …]``, e.g. out of a build's temporary folder),
    each fsynced before its rename and each destination folder after them all, so that after a power cut the new
    names hold the whole files (or the old ones)."""
    for src, _ in moves:
        fd = os.open(src, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    for src, dst in moves:
        os.replace(src, dst)
    for folder in dict.fromkeys(Path(dst).parent for _, dst in moves):
        sync_folder(folder)


def sync_folder(folder: Path) -> None:
    """fsync ``folder`` itself, so that the names just made or replaced in it are on the disk (POSIX: a rename
    is durable only once its directory is). Where a folder cannot be opened or fsynced (some file systems refuse
    it: EINVAL, EBADF, EACCES), nothing is done: the file's own fsync still holds."""
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(folder, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.EBADF, errno.EACCES, errno.ENOTSUP, errno.EROFS):
            raise
    finally:
        os.close(fd)


def _link_new(tmp: Path, path: Path) -> None:
    """Move ``tmp`` to ``path`` only if ``path`` does not exist: a hard link, which fails on an existing name
    (where the file system has no hard links: a check, then a rename)."""
    try:
        os.link(tmp, path)
    except FileExistsError as exc:
        exc.filename, exc.filename2 = str(path), None
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
            raise
        if os.path.lexists(path):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(path)) from None
        os.replace(tmp, path)
        return
    os.unlink(tmp)


def write_atomic(path: Path, data: bytes | str, exclusive: bool = False, mode: int | None = None) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically (temp + fsync + rename); an OSError names ``path``."""
    with AtomicFile(path, exclusive, mode) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


@contextlib.contextmanager
def atomic_path(path: Path):
    """The temporary name of a new ``path``, for a library that opens the file itself: the file it leaves there
    is fsynced and renamed to ``path`` when the block ends, removed when the block raises (an OSError naming the
    temporary file then names ``path``)."""
    f = AtomicFile(path)
    try:
        yield f.tmp
    except BaseException as exc:
        f.abort()
        if isinstance(exc, OSError):
            _named(exc, f.tmp, f.path)
        raise
    f.commit()


def write_failure(exc: OSError, path=None) -> str:
    """One sentence for a failed write: "no space left on device while writing X", "cannot write X: read-only
    file system", …"""
    where = exc.filename if exc.filename is not None else path
    where = where if where is not None else "the output"
    if exc.errno == errno.ENOSPC:
        return f"no space left on device while writing {where}"
    if exc.errno == errno.EDQUOT:
        return f"disk quota exceeded while writing {where}"
    if exc.errno == errno.EROFS:
        return f"cannot write {where}: read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"cannot write {where}: permission denied"
    return f"cannot write {where}: {exc.strerror or exc}"
