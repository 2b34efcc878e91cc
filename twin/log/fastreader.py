"""Reading the messages of a chunked MCAP file fast.

mcap's reader parses every record in Python (~30 µs per message here); a campaign log holds ~600 000 messages.
``iter_chunk_messages`` takes the chunk index from the file's summary (mcap's reader), decompresses each chunk
(zstandard / lz4, as mcap does) and walks its records with ``struct.unpack_from``, yielding
(channel id, log time, data) of every Message record in file order. Files without a summary or chunk index
are left to mcap's reader (``None``). Integrity is ``twin verify``'s job, not this reader's.
"""
from __future__ import annotations

import struct
from pathlib import Path

from mcap.opcode import Opcode
from mcap.reader import make_reader

_RECORD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG = struct.Struct("<HIQQ")


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def read_summary(path: Path):
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary()


def readable(path: Path) -> str | None:
    """None when the file is an MCAP whose summary reads, else why not (a quick check; ``twin verify`` is the
    full audit)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(8) != b"\x89MCAP0\r\n":
                return "not an MCAP file (bad magic)"
        summary = read_summary(path)
    except Exception as exc:  # truncated, damaged, not MCAP
        return f"{type(exc).__name__}: {exc}"
    if summary is None:
        return "no summary section (the file was not finished)"
    return None


def iter_chunk_messages(path: Path, summary=None):
    """Yield (channel_id, log_time_ns, data) for every message, or return None when there is no chunk index."""
    summary = summary if summary is not None else read_summary(path)
    if summary is None or not summary.chunk_indexes:
        return None
    return _iterate(Path(path), sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset))


def _iterate(path: Path, chunk_indexes):
    with open(path, "rb") as fh:
        for ci in chunk_indexes:
            fh.seek(ci.chunk_start_offset)
            blob = fh.read(ci.chunk_length)
            opcode, length = _RECORD.unpack_from(blob, 0)
            if opcode != Opcode.CHUNK:
                raise ValueError(f"no chunk record at byte {ci.chunk_start_offset}")
            pos = 9
            _start, _end, size, _crc = _CHUNK_HEAD.unpack_from(blob, pos)
            pos += _CHUNK_HEAD.size
            (n,) = _U32.unpack_from(blob, pos)
            compression = blob[pos + 4:pos + 4 + n].decode()
            pos += 4 + n
            (n,) = _U64.unpack_from(blob, pos)
            records = _decompress(compression, blob[pos + 8:pos + 8 + n], size)
            p, end = 0, len(records)
            while p < end:
                op, ln = _RECORD.unpack_from(records, p)
                p += 9
                if op == Opcode.MESSAGE:
                    ch, _seq, log_time, _pub = _MSG.unpack_from(records, p)
                    yield ch, log_time, records[p + 22:p + ln]
                p += ln


def iter_chunk_batches(path: Path, summary=None, batch_messages: int = 50_000):
    """Yield one dict per chunk, channel id -> (log times [ns] as an int64 array, list of data), in file order.
    Files without a chunk index go through mcap's reader in batches of ``batch_messages``."""
    import numpy as np

    summary = summary if summary is not None else read_summary(path)
    if summary is not None and summary.chunk_indexes:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            out = {}
            for ch, t, data in _iterate(Path(path), [ci]):
                entry = out.get(ch)
                if entry is None:
                    entry = out[ch] = ([], [])
                entry[0].append(t)
                entry[1].append(data)
            yield {ch: (np.array(ts, dtype=np.int64), ds) for ch, (ts, ds) in out.items()}
        return
    with open(path, "rb") as fh:
        out, n = {}, 0
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            entry = out.setdefault(channel.id, ([], []))
            entry[0].append(message.log_time)
            entry[1].append(message.data)
            n += 1
            if n >= batch_messages:
                yield {ch: (np.array(ts, dtype=np.int64), ds) for ch, (ts, ds) in out.items()}
                out, n = {}, 0
        if out:
            yield {ch: (np.array(ts, dtype=np.int64), ds) for ch, (ts, ds) in out.items()}
