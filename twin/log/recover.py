"""Recovery of a damaged or truncated MCAP file: resynchronise after every bad record, keep what is intact.

MCAP records are opcode (1 byte) + length (uint64 LE) + body. The walk reads record after record; a record is
kept when its body parses to exactly its length and, for the records that carry one, its CRC matches (a Chunk:
CRC-32 of its uncompressed records; an Attachment: CRC-32 of its fields). After a bad record the walk first tries
the record's own length (a flipped byte in a body leaves the length intact), then scans forward byte by byte
for the next plausible record start: a Chunk or Attachment whose CRC matches, or another record that parses
exactly and is followed by a plausible record header. A bad magic or header record therefore costs nothing but
itself. Schemas and channels are taken from wherever they are found: the first chunk holds them in the data
section, the summary repeats them (so a damaged first chunk loses its messages, not the channels).

What was lost is reported per channel: the message index records that follow every chunk (outside it) name the
log time of every message of a lost chunk; else the summary's chunk index gives the chunk's time range and the
statistics record the expected count; else (a truncated file) sequence gaps of the per-step channels. Knows
MCAP only.
"""
from __future__ import annotations

import io
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)

from .fastreader import decompress
from ..errors import InputError

MAGIC = b"\x89MCAP0\r\n"
PER_STEP_PREFIXES = ("/fmu/", "/tf")
_HEAD = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_READERS = {Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
            Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.CHUNK_INDEX: ChunkIndex,
            Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.STATISTICS: Statistics,
            Opcode.METADATA: Metadata, Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset,
            Opcode.DATA_END: DataEnd}
#: Smallest body of each record kind [bytes] (its fixed-size fields).
_MIN_BODY = {Opcode.HEADER: 8, Opcode.FOOTER: 20, Opcode.SCHEMA: 14, Opcode.CHANNEL: 14, Opcode.CHUNK: 40,
             Opcode.MESSAGE_INDEX: 6, Opcode.CHUNK_INDEX: 64, Opcode.ATTACHMENT: 36, Opcode.ATTACHMENT_INDEX: 52,
             Opcode.STATISTICS: 46, Opcode.METADATA: 8, Opcode.METADATA_INDEX: 12, Opcode.SUMMARY_OFFSET: 17,
             Opcode.DATA_END: 4}
MAX_UNCOMPRESSED_CHUNK = 1 << 30


class RecoverError(InputError):
    """The recovery cannot start or cannot write its output (the message says why)."""


class _Bad(Exception):
    """A record that does not parse or whose CRC does not match."""


@dataclass
class Found:
    """Everything the walk kept, and what it knows about what it lost."""

    schemas: dict = field(default_factory=dict)           # id -> Schema (first seen wins)
    channels: dict = field(default_factory=dict)          # id -> Channel
    messages: list = field(default_factory=list)          # (channel id, sequence, log_time, publish_time, data)
    attachments: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    chunks_ok: list = field(default_factory=list)         # byte offsets of the intact chunks
    bad_chunks: list = field(default_factory=list)        # {"offset", "start_ns", "end_ns"} (times when parsed)
    lost_index: dict = field(default_factory=dict)        # channel id -> log times of lost messages (message indexes)
    statistics: Statistics | None = None
    chunk_indexes: list = field(default_factory=list)
    attachment_names: set = field(default_factory=set)    # from the attachment indexes
    metadata_names: set = field(default_factory=set)      # from the metadata indexes
    damaged: list = field(default_factory=list)           # {"start", "end", "why"} byte ranges skipped
    magic_ok: bool = True
    bytes_total: int = 0
    footer_at: int | None = None                          # byte offset of the footer record
    footer: Footer | None = None
    truncated: bool = False                               # the file does not end with footer + magic


def _parse(buf: memoryview, p: int) -> tuple[int, object, int]:
    """The record at ``p``: (opcode, parsed record, end offset). Raises _Bad."""
    n = len(buf)
    if p + 9 > n:
        raise _Bad("truncated record header")
    op, length = _HEAD.unpack_from(buf, p)
    if op == Opcode.MESSAGE or op not in _READERS:
        raise _Bad(f"opcode {op:#04x} not expected here")
    if length < _MIN_BODY[op] or p + 9 + length > n:
        raise _Bad(f"length {length} does not fit the file")
    body = buf[p + 9:p + 9 + length]
    stream = ReadDataStream(io.BytesIO(body))
    try:
        rec = _READERS[op].read(stream)
    except Exception as exc:  # EndOfFile, UnicodeDecodeError, struct errors: not a record
        raise _Bad(f"{type(exc).__name__}") from None
    if stream.count != length:
        raise _Bad("body does not match its length")
    if op == Opcode.ATTACHMENT:
        (crc,) = struct.unpack_from("<I", body, length - 4)
        if crc and zlib.crc32(body[:-4]) != crc:
            raise _Bad("attachment CRC mismatch")
    return op, rec, p + 9 + length


def _chunk_records(chunk: Chunk) -> bytes:
    if chunk.uncompressed_size > MAX_UNCOMPRESSED_CHUNK:
        raise _Bad("implausible uncompressed size")
    if chunk.compression not in ("", "zstd", "lz4"):
        raise _Bad(f"unknown compression {chunk.compression!r}")
    try:
        data = decompress(chunk.compression, chunk.data, chunk.uncompressed_size)   # never beyond the stated size
    except Exception as exc:
        raise _Bad(f"does not decompress ({type(exc).__name__})") from None
    if len(data) != chunk.uncompressed_size:
        raise _Bad("uncompressed size mismatch")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Bad("chunk CRC mismatch")
    return data


def _walk_chunk(data: bytes) -> tuple[list, list, list]:
    """Schemas, channels and messages of a chunk's records (all or nothing: raises _Bad)."""
    schemas, channels, messages = [], [], []
    p, n = 0, len(data)
    view = memoryview(data)
    try:
        while p < n:
            op, ln = _HEAD.unpack_from(data, p)
            p += 9
            if p + ln > n:
                raise _Bad("record runs past the chunk")
            if op == Opcode.MESSAGE:
                ch, seq, t, pub = _MSG.unpack_from(data, p)
                messages.append((ch, seq, t, pub, bytes(view[p + 22:p + ln])))
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                rec = _READERS[op].read(ReadDataStream(io.BytesIO(view[p:p + ln])))
                (schemas if op == Opcode.SCHEMA else channels).append(rec)
            p += ln
    except _Bad:
        raise
    except Exception as exc:
        raise _Bad(f"chunk records do not parse ({type(exc).__name__})") from None
    return schemas, channels, messages


def _plausible_head(buf: memoryview, p: int) -> bool:
    """A record header could start at ``p`` (or the closing magic does)."""
    n = len(buf)
    if p == n - 8 and bytes(buf[p:]) == MAGIC:
        return True
    if p + 9 > n:
        return False
    op, length = _HEAD.unpack_from(buf, p)
    return op in _MIN_BODY and _MIN_BODY[op] <= length <= n - p - 9


def _accept(buf: memoryview, p: int, strict: bool):
    """Parse the record at ``p``; with ``strict`` (resynchronising) a record without a CRC must also be
    followed by a plausible record header. Returns (op, rec, end, chunk records or None)."""
    op, rec, end = _parse(buf, p)
    inner = None
    if op == Opcode.CHUNK:
        inner = _walk_chunk(_chunk_records(rec))
    elif strict and not (op == Opcode.ATTACHMENT and struct.unpack_from("<I", buf, end - 4)[0]):
        if not _plausible_head(buf, end):
            raise _Bad("not followed by a record")
    return op, rec, end, inner


def _resync(buf: memoryview, p: int) -> int:
    """The next offset after ``p`` where a record is accepted, or len(buf). Each opcode's next occurrence is
    searched once and kept until passed, so the scan costs O(file) whatever the bytes (zeros: one pass)."""
    n = len(buf)
    data = buf.obj
    q = p + 1
    nearest = {}
    while q < n - 8:
        # candidates are bytes holding a known opcode; find the nearest one
        for op in _MIN_BODY:
            at = nearest.get(op, q)
            if 0 <= at < q or op not in nearest:
                nearest[op] = data.find(bytes([op]), q)
        nxt = min((i for i in nearest.values() if i >= 0), default=-1)
        if nxt < 0:
            break
        try:
            _accept(buf, nxt, strict=True)
            return nxt
        except _Bad:
            q = nxt + 1
    return n


def _map(path: Path):
    """The file's bytes, memory-mapped (read-only) when it is not empty."""
    import mmap

    with open(path, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            return b""
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)


def walk(path: Path) -> Found:
    """Read every record of ``path`` that is intact (see the module docstring)."""
    data = _map(Path(path))   # the file's bytes, paged in by the OS as the walk reads them (a 2 GB file is
    buf = memoryview(data)     # not copied into memory)
    n = len(buf)
    f = Found(bytes_total=n)
    f.magic_ok = data[:8] == MAGIC
    p = 8 if f.magic_ok else 0
    if not f.magic_ok:
        f.damaged.append({"start": 0, "end": 8, "why": "bad magic"})
    lost_chunk_pending = False      # message indexes now belong to a lost chunk
    strict = not f.magic_ok
    if strict:
        p = _resync(buf, -1) if n > 9 else n
    while p < n:
        if p == n - 8 and data[p:] == MAGIC:
            break
        try:
            op, rec, end, inner = _accept(buf, p, strict)
        except _Bad as exc:
            why = str(exc)
            if data[p] == Opcode.CHUNK and p + 9 + 40 <= n:
                start_ns, end_ns = struct.unpack_from("<QQ", buf, p + 9)
                f.bad_chunks.append({"offset": p, "start_ns": start_ns, "end_ns": end_ns})
                lost_chunk_pending = True
            # 1. the damaged record's own length, if it lands on an acceptable record
            q = None
            if p + 9 <= n:
                (length,) = struct.unpack_from("<Q", buf, p + 1)
                cand = p + 9 + length
                if data[p] in _MIN_BODY and cand <= n:
                    if cand == n - 8 and data[cand:] == MAGIC:
                        q = cand
                    else:
                        try:
                            _accept(buf, cand, strict=True)
                            q = cand
                        except _Bad:
                            q = None
            # 2. byte scan
            if q is None:
                q = _resync(buf, p)
                if data[p] != Opcode.CHUNK:
                    lost_chunk_pending = True   # a chunk may have been inside the skipped bytes
            f.damaged.append({"start": p, "end": q, "why": why})
            p = q
            strict = True
            continue
        strict = False
        if op == Opcode.CHUNK:
            schemas, channels, messages = inner
            for s in schemas:
                f.schemas.setdefault(s.id, s)
            for c in channels:
                f.channels.setdefault(c.id, c)
            f.messages.extend(messages)
            f.chunks_ok.append(p)
            lost_chunk_pending = False
        elif op == Opcode.MESSAGE_INDEX:
            if lost_chunk_pending:
                f.lost_index.setdefault(rec.channel_id, []).extend(t for t, _ in rec.records)
        elif op == Opcode.SCHEMA:
            f.schemas.setdefault(rec.id, rec)
        elif op == Opcode.CHANNEL:
            f.channels.setdefault(rec.id, rec)
        elif op == Opcode.ATTACHMENT:
            f.attachments.append(rec)
        elif op == Opcode.METADATA:
            f.metadata.setdefault(rec.name, dict(rec.metadata))
        elif op == Opcode.STATISTICS:
            f.statistics = rec
        elif op == Opcode.CHUNK_INDEX:
            f.chunk_indexes.append(rec)
        elif op == Opcode.ATTACHMENT_INDEX:
            f.attachment_names.add(rec.name)
        elif op == Opcode.METADATA_INDEX:
            f.metadata_names.add(rec.name)
        elif op == Opcode.DATA_END:
            lost_chunk_pending = False
        elif op == Opcode.FOOTER:
            f.footer_at, f.footer = p, rec
        p = end
    f.truncated = not (n >= 16 and data[-8:] == MAGIC and f.footer_at == n - 8 - 29)
    _check_summary(data, f)
    return f


def _check_summary(data: bytes, f: Found) -> None:
    """Trust the summary's statistics and indexes only when its CRC (through the footer) matches."""
    ft = f.footer
    if ft is None or not ft.summary_start or ft.summary_start >= f.footer_at:
        return
    if ft.summary_crc and zlib.crc32(data[ft.summary_start:f.footer_at + 9 + 16]) != ft.summary_crc:
        f.statistics, f.chunk_indexes = None, []  # the summary CRC does not match: trust none of it
        f.attachment_names, f.metadata_names = set(), set()
        f.damaged.append({"start": ft.summary_start, "end": f.footer_at,
                          "why": "summary CRC mismatch: its statistics and indexes are not used"})


def _topic(f: Found, cid: int) -> str:
    ch = f.channels.get(cid)
    return f"{ch.topic}[{cid}]" if ch else f"channel {cid} (record lost)"


def losses(f: Found) -> dict:
    """Per channel: messages lost and their time ranges [ns]; see the module docstring for the sources. Losses
    an earlier recovery already declared (a recovered log recovered again) are not counted again."""
    already = _earlier_losses(f.metadata.get("recovered"))
    got: dict[int, list] = {}
    for cid, seq, t, _pub, _d in f.messages:
        got.setdefault(cid, []).append((seq, t))
    out: dict[int, dict] = {}

    def entry(cid):
        return out.setdefault(cid, {"messages": 0, "time_ranges_ns": []})

    # lost chunks known from the chunk index (summary) but absent from the walk
    ok = set(f.chunks_ok)
    idx_lost = [ci for ci in f.chunk_indexes if ci.chunk_start_offset not in ok]
    seen_bad = {b["offset"] for b in f.bad_chunks}
    for ci in idx_lost:
        if ci.chunk_start_offset not in seen_bad:
            f.bad_chunks.append({"offset": ci.chunk_start_offset, "start_ns": ci.message_start_time,
                                 "end_ns": ci.message_end_time})
    expected = dict(f.statistics.channel_message_counts) if f.statistics is not None else {}
    # exact: message indexes of lost chunks
    for cid, times in f.lost_index.items():
        e = entry(cid)
        if not expected:
            e["messages"] += len(times)
        e["time_ranges_ns"] += _ranges(sorted(times))
    if expected:
        for cid, n in expected.items():
            lost = n - len(got.get(cid, []))
            if lost > 0:
                entry(cid)["messages"] = lost
    # chunk time ranges for channels with no message index of a lost chunk
    for ci in idx_lost:
        # without message indexes (logs written before they came back, or a lost message index) the chunk index does not say which channels the chunk
        # held: a channel with losses and no surviving message strictly inside the chunk's time range lost there
        cids = ci.message_index_offsets or [
            cid for cid in out if not any(ci.message_start_time < t < ci.message_end_time for _, t in got.get(cid, ()))]
        for cid in cids:
            if cid not in f.lost_index and cid in out:
                out[cid]["time_ranges_ns"].append([ci.message_start_time, ci.message_end_time])
    # sequence gaps of per-step channels (truncated files, or no index at all)
    steps = _steps(f)
    for cid, ch in f.channels.items():
        if not ch.topic.startswith(PER_STEP_PREFIXES):
            continue
        pairs = sorted(got.get(cid, []))
        want = steps if steps is not None else (pairs[-1][0] + 1 if pairs else 0)
        have = {s for s, _ in pairs}
        missing = want - len(have) - already.get(ch.topic, 0)
        if missing > 0 and (cid not in out or out[cid]["messages"] < missing):
            e = entry(cid)
            e["messages"] = missing
            if not e["time_ranges_ns"]:
                e["time_ranges_ns"] = _gap_ranges(pairs, want)
    # messages on channels whose channel record is lost everywhere
    for cid, pairs in got.items():
        if cid not in f.channels:
            e = entry(cid)
            e["messages"] += len(pairs)
            e["time_ranges_ns"].append([min(t for _, t in pairs), max(t for _, t in pairs)])
    for e in out.values():
        e["time_ranges_ns"] = _merge(e["time_ranges_ns"])
    return {_topic(f, cid): e for cid, e in sorted(out.items()) if e["messages"] or e["time_ranges_ns"]}


def _steps(f: Found) -> int | None:
    end = f.metadata.get("run_end") or {}
    try:
        s = int(end.get("steps", ""))
    except ValueError:
        return None
    return s if s >= 0 else None


def _ranges(times: list[int]) -> list[list[int]]:
    return [[times[0], times[-1]]] if times else []


def _gap_ranges(pairs: list, want: int) -> list[list[int]]:
    """Time ranges around missing sequences: from the last message before a gap to the first after it
    (None = unknown: the start or end of the file)."""
    out = []
    prev_seq, prev_t = -1, None
    for seq, t in pairs + [(want, None)]:
        if seq > prev_seq + 1:
            out.append([prev_t, t])
        prev_seq, prev_t = seq, t
    return out


def _merge(ranges: list) -> list:
    known = sorted((r for r in ranges if None not in r), key=lambda r: r[0])
    merged = []
    for a, b in known:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return merged + [r for r in ranges if None in r]


def check_target(source: Path, out: Path) -> None:
    """Refuse an output that exists (the log, its manifest, any file) or whose folder is missing."""
    from .mcap_log import manifest_path

    out = Path(out)
    if Path(source).resolve() == out.resolve():
        raise RecoverError("--recover must name a new file, not the log itself")
    for p in (out, manifest_path(out)):
        if p.exists() or p.is_symlink():
            raise RecoverError(f"{p} exists; --recover never overwrites a file (name a new one)")
    if not out.parent.is_dir():
        raise RecoverError(f"{out.parent} is not a folder (create it first)")
    if out.suffix != ".mcap":
        raise RecoverError(f"{out}: the recovered file must end in .mcap (its manifest is <stem>.manifest.json)")


def recover(path: Path, out_path: Path) -> dict:
    """Write every intact record of ``path`` into the new file ``out_path`` (atomically, never over an existing
    file) with its manifest; returns what was kept and what was lost."""
    from mcap.writer import CompressionType, IndexType

    from .fastwriter import FastWriter
    from .atomic import AtomicFile, write_atomic
    from .mcap_log import CHUNK_SIZE, manifest_path, sha256_file

    path, out_path = Path(path), Path(out_path)
    check_target(path, out_path)
    f = walk(path)
    lost = losses(f)
    lost_total = sum(e["messages"] for e in lost.values())
    missing_att = sorted(f.attachment_names - {a.name for a in f.attachments})
    missing_meta = sorted(f.metadata_names - set(f.metadata))
    last_t = max((m[2] for m in f.messages), default=None)
    kept = 0
    try:
        with AtomicFile(out_path, exclusive=True) as raw:   # linked into place at the end: never over a file
            w = FastWriter(raw, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                           index_types=IndexType.ALL, enable_crcs=True, enable_data_crcs=True)
            w.start(library="hltst-twin recover")
            schema_ids = {sid: w.register_schema(sc.name, sc.encoding, sc.data)
                          for sid, sc in sorted(f.schemas.items())}
            chan_ids = {cid: w.register_channel(ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                                                dict(ch.metadata)) for cid, ch in sorted(f.channels.items())}
            for name, meta in f.metadata.items():
                if name != "recovered":
                    w.add_metadata(name, meta)
            by_topic: dict[str, int] = _earlier_losses(f.metadata.get("recovered"))  # a recovered log again
            spans = _earlier_ranges(f.metadata.get("recovered"), by_topic)
            for key, e in lost.items():
                topic = key.rsplit("[", 1)[0] if key.endswith("]") else key
                by_topic[topic] = by_topic.get(topic, 0) + e["messages"]
                if spans is not None:
                    spans.setdefault(topic, []).extend(e["time_ranges_ns"])
            w.add_metadata("recovered", {"source": path.name, "source_sha256": sha256_file(path),
                                         "lost_messages": str(sum(by_topic.values())),
                                         "lost_by_topic": json.dumps(by_topic),
                                         **({} if spans is None else {"lost_time_ranges_ns": json.dumps(spans)}),
                                         "damaged_regions": json.dumps(f.damaged),
                                         "attachments_lost": json.dumps(missing_att),
                                         "truncated": "true" if f.truncated else "false",
                                         "last_time_ns": "" if last_t is None else str(last_t)})
            for a in f.attachments:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            for cid, seq, t, pub, data in f.messages:
                if cid in chan_ids:
                    w.add_message(chan_ids[cid], t, data, pub, seq)
                    kept += 1
            w.finish()
            manifest = {"log": out_path.name, "sha256": sha256_file(raw.tmp), "bytes": raw.bytes,
                        "status": "recovered", "recovered_from": path.name, "lost_messages": lost_total}
        try:
            write_atomic(manifest_path(out_path), json.dumps(manifest, indent=2), exclusive=True)
        except BaseException:
            _drop(out_path)  # ours: linked above
            raise
    except FileExistsError as exc:
        raise RecoverError(f"{exc.filename} appeared while recovering; --recover never overwrites a file") from None
    return {"messages": kept, "chunks": len(f.chunks_ok), "truncated": f.truncated,
            "last_time_ns": last_t, "chunks_lost": len(f.bad_chunks),
            "attachments": len(f.attachments), "attachments_lost": missing_att, "metadata_lost": missing_meta,
            "damaged_regions": f.damaged, "lost": lost, "lost_messages": lost_total, "out": str(out_path),
            "manifest": str(manifest_path(out_path))}


def _earlier_losses(meta) -> dict:
    """Losses declared by an earlier recovery of the same log (they add up)."""
    try:
        d = json.loads((meta or {}).get("lost_by_topic", "{}"))
        return {k: v for k, v in d.items() if isinstance(k, str) and isinstance(v, int) and v > 0}
    except (ValueError, AttributeError):
        return {}


def _earlier_ranges(meta, earlier_losses: dict) -> dict | None:
    """The lost time ranges an earlier recovery declared ({} when it lost nothing; None when it lost messages
    but does not say where: the new record then gives no ranges either)."""
    if not earlier_losses:
        return {}
    try:
        d = json.loads((meta or {}).get("lost_time_ranges_ns", "null"))
        return {str(k): list(v) for k, v in d.items()} if isinstance(d, dict) else None
    except (ValueError, AttributeError, TypeError):
        return None


def _drop(p: Path) -> None:
    try:
        p.unlink(missing_ok=True)
    except OSError:  # e.g. a read-only folder where nothing was created
        pass
