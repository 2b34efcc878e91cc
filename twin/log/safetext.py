"""Text that survives any locale.

Under a non-UTF-8 locale (``LC_ALL=C`` with Python's UTF-8 mode off) Python decodes a non-ASCII file name from
the command line or the file system to "surrogate escapes" (U+DC80–U+DCFF, one per byte), which the OS accepts
back but a UTF-8 encoder (MCAP metadata, Rerun, a JSON reader) refuses. ``text`` turns such a string into real
text: the escaped bytes decoded as UTF-8 (``logs/prüfung-τ`` again), anything that is not UTF-8 as ``\\xNN``.
``stream_errors`` is the error handler the CLI gives stdout/stderr: escaped file-name bytes are written back as
the bytes they were (the terminal shows the name the user typed), any other character the stream's encoding
cannot hold as a backslash escape. ``json_default`` writes numpy values as JSON. Knows nothing of the table.
"""
from __future__ import annotations

import codecs
import os

STREAM_ERRORS = "twin.backslashreplace"


def text(value) -> str:
    """``str(value)`` (a path: ``os.fspath``) as a string that encodes to UTF-8 whatever its origin."""
    s = os.fspath(value) if isinstance(value, os.PathLike) else str(value)
    if isinstance(s, bytes):
        return s.decode("utf-8", "backslashreplace")
    try:
        s.encode("utf-8")
        return s
    except UnicodeEncodeError:
        pass
    try:
        raw = s.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:   # a lone surrogate that is not an escaped byte
        return s.encode("utf-8", "backslashreplace").decode("ascii")
    return raw.decode("utf-8", "backslashreplace")


def texts(obj):
    """``obj`` with every string in it (dict keys, lists, tuples) passed through ``text``: ready for JSON."""
    if isinstance(obj, str):
        return text(obj)
    if isinstance(obj, dict):
        return {text(k) if isinstance(k, str) else k: texts(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [texts(v) for v in obj]
    return obj


def json_default(o):
    """``json.dumps``'s ``default`` for twin's values: a numpy array as a list, a numpy scalar as its Python
    number; anything else is a TypeError naming its type."""
    import numpy as np   # loaded already wherever a numpy value exists

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _stream_errors(exc: UnicodeError):
    if not isinstance(exc, UnicodeEncodeError):
        raise exc
    out = bytearray()
    for ch in exc.object[exc.start:exc.end]:
        o = ord(ch)
        if 0xDC80 <= o <= 0xDCFF:
            out.append(o - 0xDC00)   # a file-name byte escaped by the OS decoding: the byte itself
        else:
            out += ch.encode("ascii", "backslashreplace")
    return bytes(out), exc.end


def install_stream_errors(*streams) -> None:
    """Give each text stream (stdout, stderr) the ``STREAM_ERRORS`` handler unless its encoding is UTF-8 (which
    holds every character). Never raises: a stream that cannot be reconfigured is left as it is."""
    try:
        codecs.lookup_error(STREAM_ERRORS)
    except LookupError:
        codecs.register_error(STREAM_ERRORS, _stream_errors)
    for stream in streams:
        enc = (getattr(stream, "encoding", None) or "").lower().replace("-", "").replace("_", "")
        if enc in ("utf8", "utf8sig"):
            continue
        try:
            stream.reconfigure(errors=STREAM_ERRORS)
        except (AttributeError, ValueError, OSError):
            pass
