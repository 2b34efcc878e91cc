"""A Rerun recording saved to an ``.rrd`` file in bounded time, whole or not at all.

Rerun's own file sink (``RecordingStream.save``, rerun-sdk 0.41) writes from a thread of its own and, at the
first failed write (a full disk, an I/O error), logs the error and stops that thread: the recording's next
blocking ``flush`` can then wait forever (``twin replay --save`` onto a full disk hung until killed), and a
failure while the footer is written at ``disconnect`` is only logged, leaving a truncated file behind a call
that succeeded. So here Rerun's file sink writes into a pipe (``/proc/self/fd/N``, or a FIFO where there is no
``/proc``) that a thread of ours always drains into an ``AtomicFile`` (temporary name, fsync, rename). Rerun
never meets a write error; ours is raised by the next ``flush`` (after every batch) or by ``commit``, as an
OSError naming the ``.rrd``, and ``abort`` removes the temporary file. Every wait is bounded: a flush by
``FLUSH_TIMEOUT_S``, the end of the recording by ``END_TIMEOUT_S`` (a timeout is an OSError naming the file).
The file holds exactly the bytes Rerun's file sink writes (one stream, one footer); memory holds at most one
pipe buffer more. Knows Rerun, nothing of the table.
"""
from __future__ import annotations

import errno
import os
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from ..atomic import AtomicFile

#: longest wait for Rerun to hand a flushed batch to the pipe [s] (a batch is ~1 MB: milliseconds on any disk)
FLUSH_TIMEOUT_S = 60.0
#: longest wait for the footer and the end of the stream after ``disconnect`` [s]
END_TIMEOUT_S = 60.0
_READ_BYTES = 1 << 20
#: the pipe's capacity asked for [bytes] (Linux allows up to /proc/sys/fs/pipe-max-size, 1 MiB by default)
PIPE_BYTES = 1 << 20
#: where a process's open files have names (Linux); elsewhere the pipe is a FIFO in a private temporary folder
PROC_FD = "/proc/self/fd"


def _pipe() -> tuple[int, str, Callable[[], None]]:
    """(the read end, a name Rerun can open for writing, a function to call once Rerun has opened it)."""
    if os.path.isdir(PROC_FD):
        r, w = os.pipe()
        try:   # a larger pipe: fewer wake-ups of the draining thread (Linux; else the default 64 KiB)
            import fcntl

            fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, AttributeError, OSError):
            pass
        return r, f"{PROC_FD}/{w}", lambda: os.close(w)
    folder = tempfile.mkdtemp(prefix="twin-rrd-")
    fifo = os.path.join(folder, "stream")
    os.mkfifo(fifo, 0o600)
    r = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)   # a reader first, so that Rerun's open does not wait
    os.set_blocking(r, True)
    return r, fifo, lambda: shutil.rmtree(folder, ignore_errors=True)


class RrdFile:
    """``rec``'s data saved to ``path`` (see the module docstring): ``flush()`` after each batch, then
    ``commit()``; ``abort()`` after any failure. The constructor's OSError names ``path``."""

    def __init__(self, rec, path: Path, blueprint=None):
        self.rec = rec
        self.path = Path(path)
        self.out = AtomicFile(self.path)
        self.error: BaseException | None = None
        self._thread = None
        try:
            if not hasattr(os, "mkfifo") and not os.path.isdir(PROC_FD):
                # no pipe to hand Rerun (Windows): its sink writes the temporary file itself, unguarded
                rec.save(str(self.out.tmp), default_blueprint=blueprint)
                return
            r, name, opened = _pipe()
            try:
                rec.save(name, default_blueprint=blueprint)   # Rerun writes the stream header here
            except BaseException:
                opened()
                os.close(r)
                raise
            opened()
            self._thread = threading.Thread(target=self._drain, args=(r,), name="twin-rrd-writer", daemon=True)
            self._thread.start()
        except BaseException:
            self.out.abort()
            raise

    def _drain(self, r: int) -> None:
        """Copy the pipe into the file until Rerun closes its end; after a failed write, read on and discard
        (Rerun's writer must never block on a full pipe)."""
        try:
            while True:
                try:
                    data = os.read(r, _READ_BYTES)
                except OSError as exc:
                    self.error = self.error or exc
                    return
                if not data:
                    return
                if self.error is None:
                    try:
                        self.out.write(data)
                    except BaseException as exc:   # an OSError naming the .rrd
                        self.error = exc
        finally:
            os.close(r)

    def _raise_error(self) -> None:
        if self.error is not None:
            raise self.error

    def _timeout(self, what: str, seconds: float) -> OSError:
        return TimeoutError(errno.ETIMEDOUT, f"{what} did not finish within {seconds:g} s", str(self.path))

    def flush(self) -> None:
        """Hand everything logged so far to the file; raise the first write error (an OSError naming the .rrd)."""
        self._raise_error()
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError:
            self._raise_error()
            raise self._timeout("Rerun's flush", FLUSH_TIMEOUT_S) from None
        self._raise_error()

    def commit(self) -> Path:
        """Flush, end the stream (Rerun writes its footer), wait for the last byte, fsync and rename."""
        self.flush()
        self.rec.disconnect()
        if self._thread is not None:
            self._thread.join(END_TIMEOUT_S)
            if self._thread.is_alive():
                raise self._timeout("the end of the recording", END_TIMEOUT_S)
        self._raise_error()
        return self.out.commit()

    def abort(self) -> None:
        """End the stream (its bytes discarded) and remove the temporary file; never raises."""
        if self.error is None:
            self.error = InterruptedError("aborted")   # the drain discards from now on
        try:
            self.rec.disconnect()
        except Exception:
            pass
        if self._thread is not None:
            self._thread.join(END_TIMEOUT_S)
        self.out.abort()
