"""Reading the messages of a chunked MCAP file fast, and never from a damaged chunk.

mcap's reader parses every record in Python (~30 µs per message here); a campaign log holds ~600 000 messages.
``iter_chunk_messages`` takes the chunk index from the file's summary (mcap's reader), decompresses each chunk
(zstandard / lz4, as mcap does) and walks its records with ``struct.unpack_from``, yielding
(channel id, log time, data) of every Message record in file order.

Every reader of a log goes through here, so every reader gets the same guarantees:

- a chunk is used only when it is what its index says (a Chunk record at that offset, inside the file, its
  uncompressed size at most ``MAX_CHUNK_BYTES``) and its CRC-32 matches; otherwise ``DamagedLog`` is raised
  before any of its messages is yielded, and its message says what is lost: every damaged chunk (number,
  byte offset, log-time range, why) and how many messages of which channels (the statistics minus what the
  intact chunks hold);
- every walk over records (``walk``, the records inside a chunk) stops at the first invalid record: opcode 0,
  or a length beyond what is left of the file or chunk. A file cannot make a walk take longer than its
  bytes allow;
- ``summary_problem`` checks the summary's CRC (through the footer) and that its records are records before the
  summary is trusted; ``check_data`` checks the data section's CRC (DataEnd), so a changed metadata record is
  not read either.

Files with a summary but no chunk index are walked record by record (``walk``) with the same checks.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.opcode import Opcode
from mcap.reader import make_reader
from ..errors import InputError

MAGIC = b"\x89MCAP0\r\n"
#: Largest uncompressed chunk a reader accepts [bytes] (the twin writes ~1 MiB chunks).
MAX_CHUNK_BYTES = 256 << 20
_RECORD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG = struct.Struct("<HIQQ")
_FOOTER = struct.Struct("<BQQQI")   # opcode, length (20), summary_start, summary_offset_start, summary_crc


class DamagedLog(InputError, ValueError):
    """A chunk of the log fails its checks; the message says which chunks and what is lost."""


class BadRecord(Exception):
    """A record that cannot be what it claims (``offset`` in the file, ``why``)."""

    def __init__(self, offset: int, why: str):
        super().__init__(f"at byte {offset}: {why}")
        self.offset, self.why = offset, why


def decompress(compression: str, data: bytes, size: int) -> bytes:
    """A chunk's records, never more than ``size`` bytes (the chunk header's uncompressed size): a compressed
    frame that would grow beyond it is refused, not decompressed (ValueError)."""
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        declared = zstandard.frame_content_size(bytes(data[:18]))   # -1: not in the frame header
        if declared > size:
            raise ValueError(f"the zstd frame declares {declared} bytes, the chunk header {size}")
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        dec = lz4.frame.LZ4FrameDecompressor()
        out = dec.decompress(bytes(data), max_length=size)
        if not dec.eof:
            raise ValueError(f"the lz4 frame holds more than the chunk header's {size} bytes (or is cut off)")
        return out
    raise ValueError(f"unsupported chunk compression {compression!r}")


def walk(fh, start: int, end: int):
    """Yield (offset, opcode, body) of every record from byte ``start`` to ``end`` of an open file, stopping at
    the closing magic or a Footer's end. Raises BadRecord at the first record that cannot be one: opcode 0, a
    length beyond ``end``, or a short read. Each record costs its own bytes, so the walk is bounded by the
    file."""
    p = start
    fh.seek(p)
    while p < end:
        if end - p == 8:
            tail = fh.read(8)
            if tail == MAGIC:
                return
            fh.seek(p)
        head = fh.read(9)
        if len(head) < 9:
            raise BadRecord(p, f"a record header needs 9 bytes, {end - p} left in the file")
        op, length = _RECORD.unpack(head)
        if op == 0:
            raise BadRecord(p, "opcode 0 is not a record (zeros or garbage)")
        if length > end - p - 9:
            raise BadRecord(p, f"record (opcode {op:#04x}) of {length} bytes runs past the end of the file "
                               f"({end - p - 9} bytes left)")
        body = fh.read(length)
        if len(body) != length:
            raise BadRecord(p, "short read")
        yield p, op, body
        p += 9 + length


def chunk_fields(body: bytes) -> tuple[int, int, int, int, str, memoryview]:
    """(message start, message end [ns], uncompressed size, uncompressed CRC, compression, compressed records)
    of a Chunk record's body; ValueError when the body does not hold them."""
    view = memoryview(body)
    if len(view) < _CHUNK_HEAD.size + 4:
        raise ValueError("chunk record too short")
    t0, t1, size, crc = _CHUNK_HEAD.unpack_from(view, 0)
    pos = _CHUNK_HEAD.size
    (n,) = _U32.unpack_from(view, pos)
    if pos + 4 + n + 8 > len(view):
        raise ValueError("chunk compression field runs past the record")
    compression = bytes(view[pos + 4:pos + 4 + n]).decode("utf-8", "replace")
    pos += 4 + n
    (n,) = _U64.unpack_from(view, pos)
    if pos + 8 + n > len(view):
        raise ValueError("chunk records run past the record")
    return t0, t1, size, crc, compression, view[pos + 8:pos + 8 + n]


def chunk_records(body: bytes) -> bytes:
    """The uncompressed records of a Chunk record's body, checked: size within ``MAX_CHUNK_BYTES``, it
    decompresses to exactly its stated size, its CRC-32 matches (when recorded). ValueError saying why not."""
    _t0, _t1, size, crc, compression, data = chunk_fields(body)
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"uncompressed size {size} bytes is beyond the {MAX_CHUNK_BYTES >> 20} MiB a chunk may hold")
    try:
        records = decompress(compression, data, size)
    except ValueError as exc:
        if "unsupported" in str(exc):
            raise
        raise ValueError(f"does not decompress ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # zstd / lz4 errors on damaged bytes
        raise ValueError(f"does not decompress ({type(exc).__name__}: {exc})") from None
    if len(records) != size:
        raise ValueError(f"decompresses to {len(records)} bytes, its header says {size}")
    if crc:
        got = zlib.crc32(records)
        if got != crc:
            raise ValueError(f"CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
    return records


def chunk_messages(records: bytes):
    """Yield (channel id, sequence, log time, data) of every Message record of a chunk's records; ValueError at a
    record that is not one (opcode 0, a length past the chunk's end, a message shorter than its header)."""
    p, end = 0, len(records)
    while p < end:
        if end - p < 9:
            raise ValueError(f"record header at byte {p} of the chunk is cut off")
        op, ln = _RECORD.unpack_from(records, p)
        if op == 0 or ln > end - p - 9:
            raise ValueError(f"invalid record at byte {p} of the chunk (opcode {op:#04x}, length {ln})")
        p += 9
        if op == Opcode.MESSAGE:
            if ln < _MSG.size:
                raise ValueError(f"message record at byte {p - 9} of the chunk is shorter than its header")
            ch, seq, log_time, _pub = _MSG.unpack_from(records, p)
            yield ch, seq, log_time, records[p + 22:p + ln]
        p += ln


def _message_list(records: bytes) -> list:
    """(channel id, log time, data) of every Message record of a chunk's records, all or nothing: ValueError at
    a record that is not one (the fast path of ``chunk_messages``)."""
    out = []
    append, head, msg = out.append, _RECORD.unpack_from, _MSG.unpack_from
    p, end = 0, len(records)
    while p < end:
        if end - p < 9:
            raise ValueError(f"record header at byte {p} of the chunk is cut off")
        op, ln = head(records, p)
        p += 9
        if op == 0 or ln > end - p:
            raise ValueError(f"invalid record at byte {p - 9} of the chunk (opcode {op:#04x}, length {ln})")
        if op == 5:   # Opcode.MESSAGE
            if ln < 22:
                raise ValueError(f"message record at byte {p - 9} of the chunk is shorter than its header")
            ch, _seq, log_time, _pub = msg(records, p)
            append((ch, log_time, records[p + 22:p + ln]))
        p += ln
    return out


def read_summary(path: Path):
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary()


def summary_problem(path: Path) -> str | None:
    """Why the file's footer or summary cannot be trusted (None when the summary CRC matches or is not
    recorded)."""
    path = Path(path)
    size = path.stat().st_size
    if size < 8 + 29 + 8:
        return "too short for an MCAP file"
    with open(path, "rb") as fh:
        fh.seek(size - 37)
        tail = fh.read(37)
        if tail[-8:] != MAGIC:
            return "the file does not end with the MCAP magic (truncated or not finished)"
        op, length, start, _offsets, crc = _FOOTER.unpack_from(tail, 0)
        if op != Opcode.FOOTER or length != 20:
            return "no footer record before the closing magic"
        if start == 0:
            return "no summary section (the file was not finished)"
        if not 8 <= start <= size - 37:
            return f"the footer's summary offset {start} is outside the file"
        if crc:
            fh.seek(start)
            got = zlib.crc32(fh.read(size - 37 - start + 25))   # summary + footer through summary_offset_start
            if got != crc:
                return f"summary CRC mismatch (stored {crc:#010x}, computed {got:#010x})"
        try:   # every summary record must be one (mcap's reader would step through zeros 9 bytes at a time)
            for _offset, _op, _body in walk(fh, start, size - 37):
                pass
        except BadRecord as exc:
            return f"the summary section does not read: {exc}"
    return None


def data_problem(path: Path) -> str | None:
    """Why the data section cannot be trusted (its CRC, stored in the DataEnd record just before the summary,
    does not match), else None (also when no CRC was recorded). One pass over the data section, ~1 GB/s."""
    path = Path(path)
    start = summary_start(path)
    if start is None or start < 8 + 13:
        return None
    with open(path, "rb") as fh:
        fh.seek(start - 13)
        op, length, stored = struct.unpack("<BQI", fh.read(13))
        if op != Opcode.DATA_END or length != 4 or not stored:
            return None
        fh.seek(0)
        crc, left = 0, start - 13
        while left > 0:
            block = fh.read(min(left, 1 << 20))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            left -= len(block)
    if crc != stored:
        return f"data section CRC mismatch (stored {stored:#010x}, computed {crc:#010x})"
    return None


def check_data(path: Path, summary=None) -> None:
    """DamagedLog when the data section's CRC fails: naming the damaged chunks when there are (``damage_text``),
    else saying that a record outside the chunks (metadata, attachment, schema or channel) changed."""
    problem = data_problem(path)
    if problem is None:
        return
    summary = summary if summary is not None else read_summary(path)
    bad, _have, _want = damage(path, summary) if summary is not None and summary.chunk_indexes else ([], {}, {})
    if bad:
        raise DamagedLog(damage_text(path, summary))
    raise DamagedLog(f"{path}: {problem}: every chunk is intact, but a record outside them (metadata, an "
                     f"attachment, a schema or channel) changed; twin verify LOG audits the file, twin verify "
                     f"--recover LOG OUT.mcap writes what is intact to a new log")


def readable(path: Path) -> str | None:
    """None when the file is an MCAP whose summary reads and matches its CRC, else why not (a quick check;
    damaged chunks are found while reading, ``twin verify`` is the full audit)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(8) != MAGIC:
                return "not an MCAP file (bad magic)"
        problem = summary_problem(path)
        if problem:
            return problem
        summary = read_summary(path)
    except Exception as exc:  # truncated, damaged, not MCAP
        return f"{type(exc).__name__}: {exc}"
    if summary is None:
        return "no summary section (the file was not finished)"
    return None


@dataclass
class ChunkDamage:
    number: int          # 1-based, in file order
    of: int              # chunks in the index
    offset: int          # byte offset of the chunk record
    start_ns: int
    end_ns: int
    why: str

    def text(self) -> str:
        return (f"chunk {self.number} of {self.of} (byte {self.offset}, log time {self.start_ns / 1e9:.3f}–"
                f"{self.end_ns / 1e9:.3f} s): {self.why}")


def _sorted_index(summary):
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _chunk_at(fh, ci, size: int) -> bytes:
    """The checked records of the chunk an index entry points to; ValueError saying why not."""
    if ci.chunk_start_offset < 8 or ci.chunk_length < 9 or ci.chunk_start_offset + ci.chunk_length > size:
        raise ValueError(f"the index puts it at bytes {ci.chunk_start_offset}+{ci.chunk_length}, outside the "
                         f"file ({size} bytes)")
    fh.seek(ci.chunk_start_offset)
    blob = fh.read(ci.chunk_length)
    op, length = _RECORD.unpack_from(blob, 0)
    if op != Opcode.CHUNK or length != ci.chunk_length - 9:
        raise ValueError("no chunk record where the index says")
    return chunk_records(blob[9:])


def _chunk_and_hint(fh, ci, size: int, end: int):
    """(checked records, message offsets its MessageIndex records list) of the chunk an index entry points to
    (the records the chunk index says follow it, read with it when they lie before ``end``: only a hint for
    ``chunkwalk.walk_chunk``); ValueError saying why not."""
    from .chunkwalk import index_offsets

    n_idx = ci.message_index_length
    if not (0 < n_idx and ci.chunk_start_offset + ci.chunk_length + n_idx <= end):
        return _chunk_at(fh, ci, size), None
    if ci.chunk_start_offset < 8 or ci.chunk_length < 9:
        raise ValueError(f"the index puts it at bytes {ci.chunk_start_offset}+{ci.chunk_length}, outside the "
                         f"file ({size} bytes)")
    fh.seek(ci.chunk_start_offset)
    blob = fh.read(ci.chunk_length + n_idx)
    op, length = _RECORD.unpack_from(blob, 0)
    if op != Opcode.CHUNK or length != ci.chunk_length - 9:
        raise ValueError("no chunk record where the index says")
    bodies, p, view = [], ci.chunk_length, memoryview(blob)
    while len(blob) - p >= 9:
        op, ln = _RECORD.unpack_from(blob, p)
        if op != Opcode.MESSAGE_INDEX or ln > len(blob) - p - 9:
            break
        bodies.append(view[p + 9:p + 9 + ln])
        p += 9 + ln
    return chunk_records(view[9:ci.chunk_length]), index_offsets(bodies)


def iter_chunk_tables(path: Path, summary=None):
    """Yield (records, ``chunkwalk.ChunkMessages``) of every chunk the summary's index lists, in file order,
    each walked with the MessageIndex records after it as the hint; DamagedLog (saying what is lost) at the
    first chunk that fails its checks, before anything of it is yielded. The summary must have a chunk index."""
    from .chunkwalk import walk_chunk

    path = Path(path)
    summary = summary if summary is not None else read_summary(path)
    size = path.stat().st_size
    end = summary_start(path) or size
    with open(path, "rb") as fh:
        for ci in _sorted_index(summary):
            try:
                records, hint = _chunk_and_hint(fh, ci, size, end)
                msgs = walk_chunk(records, hint)
            except (ValueError, struct.error):
                raise DamagedLog(damage_text(path, summary)) from None
            yield records, msgs


def damage(path: Path, summary=None) -> tuple[list[ChunkDamage], dict, dict]:
    """Check every chunk the index lists: (the damaged ones, messages per channel id in the intact ones,
    messages per channel id the statistics expect, empty when there are none)."""
    path = Path(path)
    summary = summary if summary is not None else read_summary(path)
    index = _sorted_index(summary)
    size = path.stat().st_size
    bad, have = [], {}
    with open(path, "rb") as fh:
        for k, ci in enumerate(index, start=1):
            try:
                for ch, _seq, _t, _d in chunk_messages(_chunk_at(fh, ci, size)):
                    have[ch] = have.get(ch, 0) + 1
            except (ValueError, struct.error) as exc:
                bad.append(ChunkDamage(k, len(index), ci.chunk_start_offset, ci.message_start_time,
                                       ci.message_end_time, str(exc)))
    want = dict(summary.statistics.channel_message_counts) if summary.statistics is not None else {}
    return bad, have, want


def damage_text(path: Path, summary=None) -> str:
    """What a reader refuses and why: every damaged chunk, and the messages lost per topic."""
    summary = summary if summary is not None else read_summary(path)
    bad, have, want = damage(path, summary)
    if not bad:
        return f"{path}: the chunks read differently on a second pass (the file changes while being read?)"
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    lost = {cid: n - have.get(cid, 0) for cid, n in want.items() if n > have.get(cid, 0)}
    if want:
        total = sum(lost.values())
        per = ", ".join(f"{topics.get(cid, f'channel {cid}')} {n}" for cid, n in
                        sorted(lost.items(), key=lambda kv: (-kv[1], kv[0]))[:8])
        what = f"{total} messages lost ({per}{', …' if len(lost) > 8 else ''})"
    else:
        what = "how many messages they held is unknown (no statistics record)"
    chunks = "; ".join(d.text() for d in bad[:6]) + (f"; and {len(bad) - 6} more damaged chunks" if len(bad) > 6
                                                      else "")
    return (f"{path}: {len(bad)} damaged chunk{'s' if len(bad) > 1 else ''}, not read: {chunks}; {what}; "
            f"twin verify --recover LOG OUT.mcap writes the intact chunks to a new log that declares the losses")


def iter_chunk_messages(path: Path, summary=None):
    """Yield (channel_id, log_time_ns, data) for every message; DamagedLog (saying what is lost) at the first
    chunk that fails its checks. Files with a summary but no chunk index are walked record by record."""
    summary = summary if summary is not None else read_summary(path)
    if summary is None:
        return None
    if not summary.chunk_indexes:
        return _iterate_unindexed(Path(path), summary)
    return _iterate(Path(path), _sorted_index(summary), summary)


def _iterate(path: Path, chunk_indexes, summary):
    size = path.stat().st_size
    with open(path, "rb") as fh:
        for ci in chunk_indexes:
            try:
                msgs = _message_list(_chunk_at(fh, ci, size))
            except (ValueError, struct.error):
                raise DamagedLog(damage_text(path, summary)) from None
            yield from msgs


def _iterate_unindexed(path: Path, summary):
    """Messages of a file without a chunk index: every record of the data section, chunks checked."""
    size = path.stat().st_size
    end = summary_start(path) or size
    k = 0
    with open(path, "rb") as fh:
        try:
            for offset, op, body in walk(fh, 8, end):
                if op == Opcode.MESSAGE:
                    if len(body) < _MSG.size:
                        raise BadRecord(offset, "message record shorter than its header")
                    ch, _seq, t, _pub = _MSG.unpack_from(body, 0)
                    yield ch, t, bytes(body[22:])
                elif op == Opcode.CHUNK:
                    k += 1
                    try:
                        msgs = list(chunk_messages(chunk_records(body)))
                    except (ValueError, struct.error) as exc:
                        raise BadRecord(offset, f"chunk {k}: {exc}") from None
                    pos = fh.tell()
                    for ch, _seq, t, data in msgs:
                        yield ch, t, data
                    fh.seek(pos)
                elif op in (Opcode.DATA_END, Opcode.FOOTER):
                    return
        except BadRecord as exc:
            raise DamagedLog(f"{path}: damaged record {exc}; what follows it is not read; twin verify --recover "
                             f"LOG OUT.mcap writes the intact records to a new log") from None


def summary_start(path: Path) -> int | None:
    """The footer's summary offset (None without a readable footer)."""
    size = Path(path).stat().st_size
    if size < 45:
        return None
    with open(path, "rb") as fh:
        fh.seek(size - 37)
        tail = fh.read(37)
    op, length, start, _o, _crc = _FOOTER.unpack_from(tail, 0)
    if tail[-8:] != MAGIC or op != Opcode.FOOTER or length != 20 or not 8 <= start <= size - 37:
        return None
    return start


def iter_chunk_batches(path: Path, summary=None, batch_messages: int = 50_000):
    """Yield one dict per chunk, channel id -> (log times [ns] as an int64 array, list of data), in file order
    (DamagedLog at a chunk that fails its checks). Files without a chunk index come in batches of
    ``batch_messages``."""
    import numpy as np

    summary = summary if summary is not None else read_summary(path)
    path = Path(path)
    if summary is not None and summary.chunk_indexes:
        for ci in _sorted_index(summary):
            out = {}
            for ch, t, data in _iterate(path, [ci], summary):
                entry = out.get(ch)
                if entry is None:
                    entry = out[ch] = ([], [])
                entry[0].append(t)
                entry[1].append(data)
            yield {ch: (np.array(ts, dtype=np.int64), ds) for ch, (ts, ds) in out.items()}
        return
    out, n = {}, 0
    for ch, t, data in _iterate_unindexed(path, summary):
        entry = out.setdefault(ch, ([], []))
        entry[0].append(t)
        entry[1].append(data)
        n += 1
        if n >= batch_messages:
            yield {c: (np.array(ts, dtype=np.int64), ds) for c, (ts, ds) in out.items()}
            out, n = {}, 0
    if out:
        yield {c: (np.array(ts, dtype=np.int64), ds) for c, (ts, ds) in out.items()}
