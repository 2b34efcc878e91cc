"""Audit of an MCAP log: integrity (CRCs), completeness (counts, sequences), provenance (hashes).

Checks, each reported as one line:
1. ``records``: every record reads; every chunk CRC and the data-section CRC match. Each damaged record is
   named (``chunk 3 at byte 1707479: CRC mismatch …``) and the walk goes on after it; a record that cannot be
   one (opcode 0, a length beyond the file) stops the walk there, and the summary and footer are then read
   from the end of the file when their CRC matches (with the chunks the index lists after the stop);
2. ``summary``: the summary section with its statistics and chunk index is present;
   ``indexes`` (``twin.log.indexcheck``): the MessageIndex records after every chunk list exactly its messages,
   and the summary's ChunkIndex records and Statistics equal the chunks (what indexed readers such as Foxglove
   go by); not applicable to the MessageIndex part of a log written without message indexes;
3. ``counts``: every /fmu/* and /tf channel has one message per step (steps from ``run_end``, else from the
   largest sequence);
4. ``sequence``: no gap and no repeat in the sequence numbers of those channels;
5. ``attachments``: every attachment's SHA-256 equals its entry in the ``artifacts`` metadata (the report
   attached at the end: ``run_end``'s ``report_sha256``), and every artifact is attached;
6. ``manifest``: the SHA-256 of the file equals ``<stem>.manifest.json`` (the external hash catches
   tampering that rewrites CRCs);
7. ``steps`` (``check_step_times``): sequences tied to time: on every per-step channel each message's
   ``log_time`` is its ``sequence`` × the step (``run.step_size_s``, within 1 ns of rounding) and every step
   0 … ``run_end.steps`` − 1 is present exactly once (less the declared losses of a recovered file); /events,
   /moves, /params and every other channel reference an existing step at its time. A deleted step with later
   sequences renumbered and log times kept fails here;
8. ``signature`` (only with a public key, ``twin verify --key``): ``twin.log.signing``;
9. ``recovered`` (only in a file written by ``--recover``): the source and how many messages were lost per
   topic. Counts and sequences of such a file are checked against steps minus the declared losses, so a
   recovered file verifies OK when it is intact and says what it lacks; it never claims counts = steps.
Hostile metadata (a non-numeric ``steps``, missing keys, a manifest that is a folder) fails a check with the
reason. Each chunk's records are walked in runs (``twin.log.chunkwalk``: the MessageIndex records after the chunk
say where its messages are, and the chain of records from its first byte is checked against them, never
assumed), and the counts, sequences and step times are checked on per-channel arrays, so a log verifies at
~100 MB/s (docs/speed.md). ``recover`` (``twin.log.recover``) resynchronises after damage and keeps every intact chunk and
attachment in a new, well-formed MCAP file. Knows MCAP only.
"""
from __future__ import annotations

import hashlib
import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, ChunkIndex, Footer, Metadata, Schema, Statistics

from .chunkwalk import index_offsets, walk_chunk
from .fastreader import BadRecord, chunk_fields, chunk_records, read_summary, summary_problem, summary_start, walk
from .indexcheck import IndexAudit
from .mcap_log import manifest_path, sha256_file

PER_STEP_PREFIXES = ("/fmu/", "/tf")
MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Check:
    name: str
    ok: bool
    detail: str


@dataclass
class Scan:
    """What a sequential read of the file found."""

    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    messages: dict = field(default_factory=dict)      # channel id -> sequences (uint32 array, file order)
    log_times: dict = field(default_factory=dict)     # channel id -> log times [ns] (uint64 array, file order)
    attachments: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    footer: Footer | None = None
    error: str | None = None                          # why the walk stopped before the footer
    stopped_at: int | None = None                     # byte offset where it stopped
    damaged: list = field(default_factory=list)       # {"offset", "kind", "detail"} records skipped
    chunks_ok: int = 0
    chunks_seen: int = 0
    chunks_listed: int | None = None                  # chunks in the summary's index (when read after a stop)
    data_end: bool = False
    footer_at: int | None = None                      # byte offset of the footer the walk read
    summary_from_end: bool = False                    # footer and summary read from the end after a stop
    bytes_total: int = 0
    indexes: IndexAudit | None = field(default_factory=IndexAudit)   # what the indexes say (None: not gathered)
    _parts: dict = field(default_factory=dict, repr=False)   # channel id -> [(sequences, log times)] per chunk

    def add_messages(self, channel_id: int, sequences: np.ndarray, log_times: np.ndarray) -> None:
        """Messages of one channel (in file order) of one chunk."""
        self._parts.setdefault(channel_id, []).append((sequences, log_times))

    def finish(self) -> None:
        """Join the chunks' arrays into ``messages`` and ``log_times`` (one channel at a time)."""
        for cid in list(self._parts):
            parts = self._parts.pop(cid)
            self.messages[cid] = np.concatenate([p[0] for p in parts]).astype(np.uint32, copy=False)
            self.log_times[cid] = np.concatenate([p[1] for p in parts]).astype(np.uint64, copy=False)


def scan(path: Path, validate: bool = True, on_chunk=None) -> Scan:
    """Read every record in order (``fastreader.walk``: the walk stops at the first record that cannot be one,
    so a file cannot make it take longer than its bytes allow). A chunk whose CRC fails (or that does not
    decompress) is recorded in ``damaged`` and skipped; the walk goes on after it since its length is intact.
    A chunk's records are walked by ``chunkwalk.walk_chunk`` with the MessageIndex records that follow it as
    the hint (they decide how fast, never what is read). When the walk stops early and the footer and summary
    are intact (their CRC matches), the chunks the summary's index lists after the stop are read from there,
    and the footer is taken from the file's end. ``on_chunk(records, messages)`` (``chunkwalk.ChunkMessages``)
    is called on every intact chunk, in the order read (``twin audit`` collects the log's data in the same
    pass)."""
    path = Path(path)
    out = Scan(bytes_total=path.stat().st_size)
    size = out.bytes_total
    crc = zlib.crc32(MAGIC)
    pending = None        # (offset, body) of the last chunk, read once the message indexes after it are in
    indexes = []          # (offset, body) of the MessageIndex records after it
    with open(path, "rb") as fh:
        try:
            for offset, op, body in walk(fh, 8, size):
                if op == Opcode.MESSAGE_INDEX and pending is not None:
                    indexes.append((offset, body))
                elif pending is not None:
                    _take_chunk(out, *pending, validate, indexes, on_chunk)
                    pending, indexes = None, []
                if op == Opcode.DATA_END:
                    stored = struct.unpack_from("<I", body, 0)[0] if len(body) >= 4 else 0
                    if validate and stored and stored != crc:
                        why = ("it covers the damaged chunks above" if any(
                            d["kind"].startswith("chunk") for d in out.damaged) else
                            "a record outside the chunks (metadata, attachment, …) changed")
                        out.damaged.append({"offset": offset, "kind": "data section",
                                            "detail": f"CRC mismatch (stored {stored:#010x}, computed "
                                                      f"{crc:#010x}): {why}"})
                    out.data_end = True
                elif not out.data_end:
                    crc = zlib.crc32(body, zlib.crc32(_HEAD.pack(op, len(body)), crc))
                if op == Opcode.CHUNK:
                    out.chunks_seen += 1
                    out.indexes.chunk_offsets.add(offset)
                    pending = (offset, body)
                elif op in _SUMMARY_INDEX and out.data_end:
                    try:
                        rec = _SUMMARY_INDEX[op].read(ReadDataStream(io.BytesIO(body)))
                    except Exception as exc:
                        raise BadRecord(offset, f"{_SUMMARY_INDEX[op].__name__} record does not parse "
                                                f"({type(exc).__name__})") from None
                    if op == Opcode.CHUNK_INDEX:
                        out.indexes.chunk_indexes.append(rec)
                    else:
                        out.indexes.statistics = rec
                elif op in _PARSE:
                    try:
                        rec = _PARSE[op].read(ReadDataStream(io.BytesIO(body)))
                    except Exception as exc:
                        raise BadRecord(offset, f"{_PARSE[op].__name__} record does not parse "
                                                f"({type(exc).__name__})") from None
                    if op == Opcode.ATTACHMENT and validate and len(body) >= 4 and \
                            struct.unpack_from("<I", body, len(body) - 4)[0] and \
                            zlib.crc32(body[:len(body) - 4]) != struct.unpack_from("<I", body, len(body) - 4)[0]:
                        out.damaged.append({"offset": offset, "kind": f"attachment {rec.name[:80]!r}",
                                            "detail": "CRC mismatch: its bytes changed"})
                    if op == Opcode.METADATA and not out.data_end:
                        out.indexes.metadata_records += 1
                    _take(out, rec, offset)
                    if op == Opcode.FOOTER:
                        out.footer_at = offset
                        break
            if pending is not None:
                _take_chunk(out, *pending, validate, indexes, on_chunk)
        except BadRecord as exc:
            if pending is not None:
                _take_chunk(out, *pending, validate, indexes, on_chunk)
            out.error = str(exc)
            out.stopped_at = exc.offset
            _after_stop(path, out, validate, on_chunk)
    out.finish()
    return out


_HEAD = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_PARSE = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.ATTACHMENT: Attachment, Opcode.METADATA: Metadata,
          Opcode.FOOTER: Footer}
_SUMMARY_INDEX = {Opcode.CHUNK_INDEX: ChunkIndex, Opcode.STATISTICS: Statistics}


def _take_chunk(out: Scan, offset: int, body: bytes, validate: bool, indexes=(), on_chunk=None) -> None:
    """A chunk's schemas, channels and messages (``indexes``: (file offset, body) of the MessageIndex records
    after it, the walk's hint, compared with the messages by ``out.indexes``); a damaged one goes to
    ``out.damaged`` whole (nothing of it is taken)."""
    inner = []

    def parse(op, data):
        try:
            inner.append(_PARSE[op].read(ReadDataStream(io.BytesIO(data))))
        except Exception as exc:
            raise ValueError(f"{_PARSE[op].__name__} record in the chunk does not parse "
                             f"({type(exc).__name__})") from None

    try:
        t0, t1, size, _crc, compression, data = chunk_fields(body)
        records = chunk_records(body) if validate else None
        if records is None:
            from .fastreader import decompress

            records = decompress(compression, data, size)
        msgs = walk_chunk(records, index_offsets([b for _, b in indexes]), parse)
    except (ValueError, struct.error) as exc:
        t0, t1 = (struct.unpack_from("<QQ", body, 0) if len(body) >= 16 else (0, 0))
        out.damaged.append({"offset": offset, "kind": f"chunk {out.chunks_seen}",
                            "detail": f"{exc}; its messages (log time {t0 / 1e9:.3f}–{t1 / 1e9:.3f} s) are not "
                                      f"counted", "start_ns": t0, "end_ns": t1})
        return
    out.chunks_ok += 1
    for r in inner:
        _take(out, r, offset)
    if on_chunk is not None:
        on_chunk(records, msgs)
    groups = msgs.by_channel()
    for cid, _pos, _len, seq, log_time in groups:
        out.add_messages(cid, seq, log_time)
    if out.indexes is not None:
        out.indexes.add_chunk(offset, 9 + len(body), t0, t1, compression, len(data), size, msgs.position,
                              msgs.channel, msgs.log_time, [(g[0], g[1], g[4]) for g in groups], indexes)


def _take(out: Scan, r, offset: int = 0) -> None:
    """One parsed record into ``out``; a Schema or Channel record that repeats an id with other contents (the
    summary's copy, or a chunk's, differing from the first) is an ``indexes`` problem: readers that take the
    summary's (the indexed ones) would show another topic, encoding or schema than the data section's."""
    if isinstance(r, (Schema, Channel)):
        known = out.schemas if isinstance(r, Schema) else out.channels
        first = known.get(r.id)
        if first is None:
            known[r.id] = r
        elif first != r:
            out.indexes.redefined(offset, r, first)
    elif isinstance(r, Attachment):
        out.attachments.append(r)
    elif isinstance(r, Metadata):
        out.metadata[r.name] = dict(r.metadata)
    elif isinstance(r, Footer):
        out.footer = r


def _after_stop(path: Path, out: Scan, validate: bool, on_chunk=None) -> None:
    """The walk stopped at ``out.stopped_at``: when the footer and summary are intact, take the footer, the
    summary's schemas and channels, and every chunk its index lists after the stop (the MessageIndex records
    the index puts after each one are the walk's hint)."""
    if summary_problem(path) is not None:
        return
    try:
        summary = read_summary(path)
    except Exception:  # a summary whose CRC matches but does not parse: nothing more to learn
        return
    if summary is None:
        return
    out.summary_from_end = True
    out.indexes.chunk_indexes = list(summary.chunk_indexes)
    out.indexes.statistics = summary.statistics
    start = summary_start(path)
    with open(path, "rb") as fh:
        fh.seek(out.bytes_total - 37)
        out.footer = Footer.read(ReadDataStream(io.BytesIO(fh.read(29)[9:])))
        for rec in (*summary.schemas.values(), *summary.channels.values()):
            _take(out, rec, start or 0)
        after = sorted((ci for ci in summary.chunk_indexes if ci.chunk_start_offset > out.stopped_at),
                       key=lambda c: c.chunk_start_offset)
        out.chunks_listed = len(summary.chunk_indexes)
        n_before = len(summary.chunk_indexes) - len(after)
        out.chunks_seen = n_before
        for ci in after:
            if ci.chunk_start_offset + ci.chunk_length > (start or out.bytes_total):
                continue
            fh.seek(ci.chunk_start_offset)
            blob = fh.read(ci.chunk_length)
            op, length = _HEAD.unpack_from(blob, 0) if len(blob) >= 9 else (0, 0)
            out.chunks_seen += 1
            out.indexes.chunk_offsets.add(ci.chunk_start_offset)
            if op != Opcode.CHUNK or length != ci.chunk_length - 9:
                out.damaged.append({"offset": ci.chunk_start_offset, "kind": f"chunk {out.chunks_seen}",
                                    "detail": "no chunk record where the summary's index says"})
                continue
            hint = []
            if 0 < ci.message_index_length <= (start or out.bytes_total) - ci.chunk_start_offset - ci.chunk_length:
                hint = _message_index_bodies(fh.read(ci.message_index_length), ci.chunk_start_offset + ci.chunk_length)
            _take_chunk(out, ci.chunk_start_offset, blob[9:], validate, hint, on_chunk)


def _message_index_bodies(data: bytes, at: int = 0) -> list:
    """(file offset, body) of the MessageIndex records at the start of ``data`` (read from byte ``at`` of the
    file), up to the first record that is not one."""
    out, p = [], 0
    while len(data) - p >= 9:
        op, ln = _HEAD.unpack_from(data, p)
        if op != Opcode.MESSAGE_INDEX or ln > len(data) - p - 9:
            break
        out.append((at + p, data[p + 9:p + 9 + ln]))
        p += 9 + ln
    return out


def verify(path: Path, public_key=None, on_chunk=None) -> list[Check]:
    """Every check of the module docstring; with ``public_key`` (an Ed25519 public key or its PEM file) also
    ``signature`` (``twin.log.signing.check_signature``): an unsigned log, another key's signature or a change
    after signing fails. ``on_chunk``: see ``scan``."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        return [Check("records", False, f"cannot read {path}: {exc}")]
    if head != MAGIC:
        return [Check("records", False, f"{path} is not an MCAP file (bad magic)")]
    return check_scan(path, scan(path, on_chunk=on_chunk), public_key)


def check_scan(path: Path, s: Scan, public_key=None) -> list[Check]:
    """The checks of ``verify`` on what a read of the file at ``path`` found (``scan``; ``bench/verify_bench.py``
    fills a ``Scan`` with mcap's own reader to time the same checks that way)."""
    path = Path(path)
    checks: list[Check] = []
    with open(path, "rb") as fh:
        fh.seek(max(0, s.bytes_total - 8))
        ends_with_magic = fh.read(8) == MAGIC
    problems = [f"{d['kind']} at byte {d['offset']}: {d['detail']}" for d in s.damaged]
    if s.error:
        kind = "damaged" if ends_with_magic else "truncated (the file does not end with the MCAP magic)"
        problems.append(f"{kind}: the walk stopped {s.error}" +
                        ("; the footer and summary at the end are intact: the chunks its index lists after that "
                         "were read from there" if s.summary_from_end else ""))
    elif s.footer is None:
        problems.append(f"truncated: the file ends at byte {s.bytes_total} without a footer (not finished)")
    elif s.footer_at is not None and (s.footer_at + 29 + 8 != s.bytes_total or not ends_with_magic):
        extra = s.bytes_total - (s.footer_at + 29)
        problems.append(f"after the footer at byte {s.footer_at}: {extra} bytes where the closing magic (8) "
                        f"belongs")
    listed = f" of {s.chunks_listed}" if s.chunks_listed is not None else f" of {s.chunks_seen}"
    if problems:
        checks.append(Check("records", False, "; ".join(problems[:8]) + (f"; and {len(problems) - 8} more"
                                                                           if len(problems) > 8 else "") +
                            f"; {s.chunks_ok}{listed} chunks intact (twin verify --recover writes them out)"))
    else:
        checks.append(Check("records", True, f"{s.chunks_ok} chunks, chunk and data-section CRCs match"))
    if s.footer is not None and s.footer.summary_start:
        crc_ok, crc_text = _summary_crc(path, s.footer)
        checks.append(Check("summary", crc_ok, f"summary at byte {s.footer.summary_start}, {crc_text}" +
                            (" (read from the end of the file)" if s.summary_from_end else "")))
    elif s.footer is not None:
        checks.append(Check("summary", False, "no summary section (the footer records none)"))
    else:
        checks.append(Check("summary", False, "no summary section (file not finished)"))
    checks.append(check_indexes(s))
    end = s.metadata.get("run_end")
    per_step = {cid: ch for cid, ch in s.channels.items() if ch.topic.startswith(PER_STEP_PREFIXES)}
    largest = max((int(v.max()) + 1 for cid, v in s.messages.items() if cid in per_step and len(v)), default=0)
    steps, source, steps_problem = largest, "largest sequence (no run_end record)", None
    if end is not None:
        raw = end.get("steps")
        try:
            steps, source = int(str(raw).strip()), "run_end"
            if steps < 0:
                raise ValueError
        except (TypeError, ValueError):
            steps, steps_problem = largest, f"run_end steps {str(raw)[:40]!r} is not a step count"
    recovered, lost_by_topic = _recovered(s.metadata.get("recovered"))
    if recovered is not None and not recovered.ok:
        lost_by_topic = {}
    origin = check_recovery_source(path, s.metadata.get("recovered"))
    if origin is not None and not origin.ok:   # losses are trusted only from a record that names its source
        lost_by_topic = {}
    checks_counts_bad = []
    for cid, ch in per_step.items():
        want = steps - lost_by_topic.get(ch.topic, 0)
        have = len(s.messages.get(cid, []))
        if have != want:
            checks_counts_bad.append(f"{ch.topic}[{cid}] {have}" + (f" (expected {want})" if want != steps else ""))
    detail = f"{len(per_step)} per-step channels, {steps} steps ({source})"
    if lost_by_topic:
        detail += "; the recovery declares " + ", ".join(f"{t}: {n} lost" for t, n in sorted(lost_by_topic.items())
                                                         if n) + "; counts = steps - lost"
    if steps_problem:
        detail += f"; {steps_problem}"
    if checks_counts_bad:
        detail += f"; wrong counts: {', '.join(checks_counts_bad)}"
    checks.append(Check("counts", not checks_counts_bad and bool(per_step) and steps_problem is None, detail))
    gaps = []
    for cid, ch in per_step.items():
        seqs = s.messages.get(cid, _NONE).astype(np.int64)
        declared = lost_by_topic.get(ch.topic, 0)
        if declared:  # a recovered log: gaps exactly where messages were declared lost, no repeats
            ok = (bool(np.all(seqs[1:] > seqs[:-1])) and (not len(seqs) or int(seqs[-1]) < steps)
                  and steps - len(seqs) == declared)      # strictly increasing in file order, all below steps
            if not ok:
                gaps.append(f"{ch.topic}[{cid}] sequences do not match the {declared} declared lost")
        elif not np.array_equal(seqs, np.arange(len(seqs))):
            ss = np.sort(seqs)
            off = np.flatnonzero(ss != np.arange(len(ss)))
            missing = int(off[0]) if len(off) else len(ss)
            gaps.append(f"{ch.topic}[{cid}] first gap at sequence {missing}")
    n_declared = sum(lost_by_topic.get(t, 0) for t in {ch.topic for ch in per_step.values()})
    checks.append(Check("sequence", not gaps, ("no gaps" if not n_declared else
                                                f"gaps only where the recovery declares losses ({n_declared})")
                        if not gaps else "; ".join(gaps)))
    checks.append(check_step_times(s, steps, lost_by_topic))
    if recovered is not None:
        checks.append(recovered)
    if origin is not None:
        checks.append(origin)
    artifacts = s.metadata.get("artifacts")
    if artifacts is None:
        checks.append(Check("attachments", False, "no artifacts metadata record"))
    else:
        problems = []
        attached = set()
        expected = dict(artifacts)
        if end is not None and end.get("report_sha256"):   # the report, attached at the end of the run
            expected["report.json"] = end["report_sha256"]
        for a in s.attachments:
            attached.add(a.name)
            digest = hashlib.sha256(a.data).hexdigest()
            if expected.get(a.name) != digest:
                problems.append(f"{a.name}: SHA-256 {digest[:12]}… does not match artifacts "
                                f"({str(expected.get(a.name))[:12]}…)")
        for name in expected:
            if name not in attached:
                problems.append(f"{name}: listed in artifacts but not attached")
        checks.append(Check("attachments", not problems,
                            f"{len(s.attachments)} attachments match their SHA-256" if not problems
                            else "; ".join(problems)))
    file_digest = None
    mpath = manifest_path(path)
    if not mpath.exists():
        checks.append(Check("manifest", False, f"no manifest {mpath.name} next to the log"))
    else:
        try:
            manifest = json.loads(mpath.read_bytes())
            want = manifest["sha256"]
            if not isinstance(want, str):
                raise TypeError("sha256 is not a string")
        except OSError as exc:
            checks.append(Check("manifest", False, f"cannot read {mpath}: {exc.strerror or exc}"))
        except (ValueError, KeyError, TypeError) as exc:
            checks.append(Check("manifest", False, f"{mpath.name} is not a valid manifest: "
                                                   f"{type(exc).__name__}: {str(exc)[:200]}"))
        else:
            got, n = file_digest = _digest(path)
            checks.append(Check("manifest", got == want, "file SHA-256 matches the manifest" if got == want
                                else f"file SHA-256 {got[:16]}… differs from the manifest's {want[:16]}…"))
    if public_key is not None:
        from .signing import check_signature

        checks.append(Check("signature", *check_signature(path, public_key, file_digest)))
    return checks


_NONE = np.zeros(0, dtype=np.uint32)


def check_indexes(s: Scan) -> Check:
    """``indexes`` (``twin.log.indexcheck``): the MessageIndex records after every chunk, the summary's
    ChunkIndex records and its Statistics agree with what the chunks hold."""
    if s.indexes is None:
        return Check("indexes", False, "the indexes were not gathered by this read of the file")
    if s.footer is None or not s.footer.summary_start:
        return Check("indexes", False, "no summary section: no ChunkIndex or Statistics to compare")
    complete = s.error is None and s.data_end
    damaged = sum(1 for d in s.damaged if d["kind"].startswith("chunk"))
    ok, detail = s.indexes.check(s.channels, complete, damaged, s.chunks_seen, len(s.attachments), len(s.schemas))
    return Check("indexes", ok, detail)


#: |log_time − sequence × step| allowed [ns]: the logger rounds (offset + k·h)·1e9 of float times
STEP_TIME_TOL_NS = 1


def check_step_times(s: Scan, steps: int, lost_by_topic: dict) -> Check:
    """``steps``: log_time = sequence × step on every channel; every step 0 … steps − 1 once on each per-step
    channel (a recovered file: missing only as many as declared lost, inside the declared time ranges)."""
    raw = (s.metadata.get("run") or {}).get("step_size_s")
    try:
        step_s = float(str(raw).strip())
        if not (step_s > 0 and np.isfinite(step_s)):
            raise ValueError
    except (TypeError, ValueError):
        return Check("steps", False, f"run metadata step_size_s {str(raw)[:40]!r} is not a step size: log times "
                                     f"cannot be tied to steps")
    problems = []
    ranges = _declared_ranges(s.metadata.get("recovered"))
    per_step = 0
    for cid, ch in sorted(s.channels.items()):
        seqs = s.messages.get(cid, _NONE).astype(np.int64)
        name = f"{ch.topic}[{cid}]"
        if len(seqs) == 0:
            continue
        bad = np.flatnonzero(seqs >= steps)        # sequences are u32: never negative
        if len(bad):
            i = int(bad[0])
            problems.append(f"{name}: message {i} references step {int(seqs[i])}, the log has steps 0 … {steps - 1}")
            continue
        bad = _off_step(s.log_times[cid], seqs, step_s)
        if len(bad):
            i = int(bad[0])
            problems.append(f"{name}: message {i} (sequence {int(seqs[i])}) has log_time {int(s.log_times[cid][i])} "
                            f"ns, step {int(seqs[i])} is at {round(int(seqs[i]) * step_s * 1e9)} ns")
            continue
        if not ch.topic.startswith(PER_STEP_PREFIXES):
            continue
        per_step += 1
        if np.all(seqs[1:] > seqs[:-1]):               # in order, once each (what a log holds): no sort
            u = seqs
        else:
            u, c = np.unique(seqs, return_counts=True)     # no allocation by the (untrusted) step count
            if np.any(c > 1):
                k = int(np.flatnonzero(c > 1)[0])
                problems.append(f"{name}: step {int(u[k])} appears {int(c[k])} times")
                continue
        n_missing = steps - len(u)
        declared = lost_by_topic.get(ch.topic, 0)
        gaps = _gaps(u, steps)
        if n_missing != declared:
            if not n_missing:
                problems.append(f"{name}: {declared} declared lost, none missing")
            elif declared:
                problems.append(f"{name}: {n_missing} steps missing (the first {gaps.first()}), {declared} "
                                f"declared lost")
            else:
                problems.append(f"{name}: step {gaps.first()} missing")
            continue
        if gaps and ranges is not None:
            outside = gaps.first_outside(_step_spans(ranges.get(ch.topic, []), step_s, steps))
            if outside is not None:
                problems.append(f"{name}: step {outside} is missing outside the time ranges the recovery "
                                f"declares lost")
    if problems:
        return Check("steps", False, "; ".join(problems[:6]) + (f"; {len(problems) - 6} more" if len(problems) > 6
                                                                else ""))
    return Check("steps", True, f"log_time = sequence × {step_s:g} s on every channel; steps 0 … {steps - 1} once "
                                f"on each of {per_step} per-step channels" +
                 (" (less the declared losses)" if any(lost_by_topic.values()) else ""))


def _digest(path: Path) -> tuple[str, int]:
    """(SHA-256 hex, bytes) of the file, read once for the manifest and the signature checks."""
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


class _gaps:
    """The runs [start, end] of steps 0 … steps − 1 missing from ``u`` (sorted, distinct, non-empty): the ones
    before each present step as arrays, the one after the last present step apart (``steps`` may exceed int64)."""

    def __init__(self, u: np.ndarray, steps: int):
        starts = np.r_[0, u[:-1] + 1]
        keep = starts <= u - 1
        self.start, self.end = starts[keep], u[keep] - 1
        last = int(u[-1]) + 1
        self.tail = (last, steps - 1) if last <= steps - 1 else None

    def __bool__(self) -> bool:
        return bool(len(self.start)) or self.tail is not None

    def first(self) -> int:
        return int(self.start[0]) if len(self.start) else self.tail[0]

    def first_outside(self, spans: list) -> int | None:
        """The first step of the first gap that lies in none of ``spans`` (sorted, disjoint [a, b]), or None."""
        if len(self.start):    # these gaps lie below 2^32 (sequences are u32): spans clipped to int64 compare
            a = np.array([min(x, 1 << 62) for x, _ in spans], dtype=np.int64)
            b = np.array([min(y, 1 << 62) for _, y in spans], dtype=np.int64)
            k = np.searchsorted(a, self.start, side="right") - 1
            inside = np.zeros(len(self.start), dtype=bool)
            ok = k >= 0
            inside[ok] = self.end[ok] <= b[k[ok]]
            out = np.flatnonzero(~inside)
            if len(out):
                return int(self.start[out[0]])
        if self.tail is not None and not any(a <= self.tail[0] and self.tail[1] <= b for a, b in spans):
            return self.tail[0]
        return None


def _off_step(log_times: np.ndarray, seqs: np.ndarray, step_s: float) -> np.ndarray:
    """Indexes of the messages whose log time [ns] (uint64) is more than ``STEP_TIME_TOL_NS`` from
    round(sequence × step); a step time beyond int64 [ns] is off whatever the log time."""
    want = np.rint(seqs * (step_s * 1e9))
    fits = want < 2.0 ** 63
    t = log_times.astype(np.int64)     # wraps above 2^63 − 1: those never fit (``big``)
    big = log_times > np.uint64(2 ** 63 - 1)
    off = np.abs(t - np.where(fits, want, 0).astype(np.int64))
    return np.flatnonzero(~fits | big | (off > STEP_TIME_TOL_NS))


def check_recovery_source(path: Path, meta) -> Check | None:
    """``recovery source`` (a recovered file only): the ``recovered`` record must name the SHA-256 of the file it
    was recovered from, and where that file is still next to this one, it must be that file. A record that does
    not is not trusted: its declared losses are then not subtracted from the counts."""
    if meta is None:
        return None
    digest = str(meta.get("source_sha256", ""))
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        return Check("recovery source", False, f"the recovered record names no source SHA-256 "
                                               f"({digest[:20]!r}): its declared losses are not trusted")
    try:
        lost = int(meta.get("lost_messages", "0"))
    except (ValueError, TypeError):
        lost = 0
    if lost > 0 and _declared_ranges(meta) in (None, {}):
        return Check("recovery source", False, f"the recovered record declares {lost} lost messages but not "
                                               f"their time ranges: its declared losses are not trusted")
    name = Path(str(meta.get("source", ""))).name
    src = Path(path).with_name(name) if name else None
    if src is not None and src.is_file() and src.resolve() != Path(path).resolve():
        got = sha256_file(src)
        if got != digest:
            return Check("recovery source", False, f"{name} next to the log has SHA-256 {got[:16]}…, the recovered "
                                                   f"record names {digest[:16]}…: its declared losses are not trusted")
        return Check("recovery source", True, f"{name} next to the log has the SHA-256 the record names")
    return Check("recovery source", True, f"the record names source {name or '?'} with SHA-256 {digest[:16]}… "
                                          f"(the source is not next to the log: not compared)")


def _step_spans(ranges: list, step_s: float, steps: int) -> list[tuple[int, int]]:
    """Declared [start, end] log-time ranges [ns] (None: open) as step intervals, merged when they touch."""
    import math

    out = []
    for a, b in ranges:
        lo = 0 if a is None else math.ceil(a / (step_s * 1e9) - 1e-9)
        hi = steps - 1 if b is None else math.floor(b / (step_s * 1e9) + 1e-9)
        if lo <= hi:
            out.append((lo, hi))
    merged: list[tuple[int, int]] = []
    for lo, hi in sorted(out):
        if merged and lo <= merged[-1][1] + 1:
            merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
        else:
            merged.append((lo, hi))
    return merged


def _declared_ranges(meta) -> dict | None:
    """Per topic, the [start, end] log-time ranges [ns] a recovery declares lost (None ends: open), or None when
    the record does not give them."""
    if not meta or "lost_time_ranges_ns" not in meta:
        return None
    try:
        d = json.loads(meta["lost_time_ranges_ns"])
        return {str(k): [(None if a is None else int(a), None if b is None else int(b)) for a, b in v]
                for k, v in d.items()}
    except (ValueError, TypeError, AttributeError):
        return {}


def _recovered(meta) -> tuple[Check | None, dict]:
    """The ``recovered`` metadata of a file written by ``twin verify --recover``: a check stating the losses,
    and lost messages per topic."""
    if meta is None:
        return None, {}
    try:
        n = int(meta.get("lost_messages", ""))
        by_topic = json.loads(meta.get("lost_by_topic", "{}"))
        if n < 0 or not isinstance(by_topic, dict) or not all(
                isinstance(k, str) and isinstance(v, int) and v >= 0 for k, v in by_topic.items()):
            raise ValueError("lost counts are not counts")
    except (ValueError, TypeError) as exc:
        return Check("recovered", False, f"recovered metadata does not read: {exc}"), {}
    src = str(meta.get("source", "?"))[:200]
    tail = ""
    if meta.get("truncated") == "true":
        t = meta.get("last_time_ns", "")
        tail = (f"; the source was truncated: what it held after t = {int(t) / 1e9:.3f} s is unknown"
                if t.isdigit() else "; the source was truncated: what it held after its last message is unknown")
    if n == 0:
        return Check("recovered", True, f"recovered from {src}: no messages lost{tail}"), by_topic
    worst = ", ".join(f"{t} {k}" for t, k in sorted(by_topic.items(), key=lambda kv: -kv[1])[:6] if k)
    return Check("recovered", True, f"recovered from {src}: {n} messages lost ({worst}); the counts and sequence "
                                    f"checks hold against these declared losses{tail}"), by_topic


def _summary_crc(path: Path, footer: Footer) -> tuple[bool, str]:
    """CRC-32 of the summary section through the footer's summary_offset_start field (MCAP spec)."""
    if footer.summary_crc == 0:
        return True, "summary CRC not recorded"
    size = path.stat().st_size
    end = size - 8 - 4  # magic, then the crc field itself
    with open(path, "rb") as fh:
        fh.seek(footer.summary_start)
        data = fh.read(end - footer.summary_start)
    got = zlib.crc32(data)
    if got != footer.summary_crc:
        return False, f"summary CRC mismatch (stored {footer.summary_crc:#010x}, computed {got:#010x})"
    return True, "summary CRC matches"


def recover(path: Path, out_path: Path) -> dict:
    """See ``twin.log.recover.recover``: every intact record into a new file, with what was lost."""
    from .recover import recover as _recover

    return _recover(path, out_path)
