"""The ``indexes`` check of ``twin verify``: an MCAP file's indexes say what its chunks hold.

Indexed readers (Foxglove, mcap's ``SeekingReader``, this twin's fast reader) find messages through the indexes,
not by walking the chunks: the MessageIndex records after each chunk (per channel, the (log time, offset)
of each of its messages in the chunk's uncompressed records), the summary's ChunkIndex records (per chunk, its
offset, length, time range, compression, sizes and where its MessageIndex records are) and the summary's
Statistics (counts and time range). A log whose chunks verify but whose indexes point elsewhere shows a viewer
other data than ``twin verify`` vouched for. ``IndexAudit`` collects, during verify's one pass, what each intact
chunk holds (the arrays ``chunkwalk`` gathers anyway) next to what its indexes say, and ``check`` compares them:

- every chunk's MessageIndex records, one per channel present in it and none for another channel, list
  exactly its messages: the same (log time, offset) pairs, each offset the start of a Message record of that
  channel, every message listed once (the order of the entries is free);
- the chunk record's message start/end time are its messages' smallest and largest log time;
- one ChunkIndex per chunk, none for a chunk that is not there, each equal to the chunk: ``chunk_start_offset``,
  ``chunk_length``, ``message_index_offsets`` (channel → the file offset of its MessageIndex record),
  ``message_index_length``, ``compression``, ``compressed_size``, ``uncompressed_size``,
  ``message_start_time``, ``message_end_time``;
- Statistics: ``message_count``, ``channel_message_counts``, ``message_start_time`` / ``message_end_time``,
  ``chunk_count``, ``attachment_count``, ``metadata_count``, ``schema_count``, ``channel_count``.

A log written without message indexes (none after any chunk, every ChunkIndex listing none) has that part
marked not applicable, as a log without ChunkIndex or Statistics records has those parts; a log where some chunks
have them and others not fails. The comparison is per channel on arrays (no sort unless they differ), so it adds
little to the walk. Knows MCAP only.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

_U16_U32 = struct.Struct("<HI")
#: problems kept in full (the check names the first ones, then how many more)
_KEEP = 6


@dataclass
class ChunkFacts:
    """What one intact chunk is, as the file holds it (offsets [bytes] in the file, times [ns])."""

    offset: int
    length: int                 # the whole Chunk record, opcode and length included
    start_ns: int               # the chunk record's message_start_time
    end_ns: int                 # … message_end_time
    compression: str
    compressed_size: int
    uncompressed_size: int
    index_offsets: dict         # channel id -> file offset of its MessageIndex record after the chunk
    index_length: int           # bytes of the MessageIndex records after the chunk
    messages: int


@dataclass
class IndexAudit:
    """The facts ``check`` compares, gathered chunk by chunk (``add_chunk``) and from the summary
    (``chunk_indexes``: mcap ``ChunkIndex`` records, ``statistics``: an mcap ``Statistics`` record or None)."""

    chunks: list = field(default_factory=list)            # ChunkFacts of every intact chunk, in file order
    chunk_offsets: set = field(default_factory=set)       # file offsets of every chunk record seen (damaged too)
    problems: list = field(default_factory=list)          # (chunk offset, channel id or None, text) of the chunks
    n_problems: int = 0
    with_index: int = 0                                   # chunks followed by MessageIndex records
    entries: int = 0                                      # MessageIndex entries compared
    counts: dict = field(default_factory=dict)            # channel id -> messages in the intact chunks
    t_min: int | None = None
    t_max: int | None = None
    chunk_indexes: list = field(default_factory=list)
    statistics: object = None
    metadata_records: int = 0

    def _problem(self, offset: int, cid, text: str) -> None:
        self.n_problems += 1
        if len(self.problems) < _KEEP:
            self.problems.append((offset, cid, text))

    def redefined(self, offset: int, record, first) -> None:
        """A Schema or Channel record at (or in the chunk at) ``offset`` that gives an id already defined
        other contents: a problem named by the id and the first field that differs."""
        kind = type(record).__name__
        fields = ("topic", "message_encoding", "schema_id", "metadata") if kind == "Channel" else \
            ("name", "encoding", "data")
        what = next((f for f in fields if getattr(record, f, None) != getattr(first, f, None)), "contents")
        shown = {"data": "its data"}.get(what, f"{what} {getattr(record, what, None)!r:.80} "
                                                 f"(first {getattr(first, what, None)!r:.80})")
        self._problem(offset, record.id if kind == "Channel" else None,
                      f"a {kind} record redefines {kind.lower()} {record.id}: {shown}")

    def add_chunk(self, offset: int, length: int, start_ns: int, end_ns: int, compression: str,
                  compressed_size: int, uncompressed_size: int, position: np.ndarray, channel: np.ndarray,
                  log_time: np.ndarray, groups, index_records) -> None:
        """One intact chunk: its record's fields; its messages (``position`` in its uncompressed records, file
        order; ``channel``; ``log_time`` [ns]), ``groups`` [(channel id, positions, log times)] per channel
        in file order; ``index_records`` [(file offset, body)] of the MessageIndex records after it."""
        n = len(position)
        if len(groups) == 1:
            cids, pos_all, t_all = [groups[0][0]], groups[0][1], groups[0][2]
        else:
            cids = [g[0] for g in groups]
            pos_all = np.concatenate([g[1] for g in groups]) if groups else position
            t_all = np.concatenate([g[2] for g in groups]) if groups else log_time
        if n:
            lo, hi = int(t_all.min()), int(t_all.max())
            self.t_min = lo if self.t_min is None else min(self.t_min, lo)
            self.t_max = hi if self.t_max is None else max(self.t_max, hi)
            if (start_ns, end_ns) != (lo, hi):
                self._problem(offset, None, f"the chunk record gives message times {start_ns}–{end_ns} ns, its "
                                            f"messages span {lo}–{hi} ns")
        for cid, pos, _t in groups:
            self.counts[cid] = self.counts.get(cid, 0) + len(pos)
        offsets, index_length = {}, 0
        parsed = {}
        for at, body in index_records:
            index_length += 9 + len(body)
            if len(body) < 6:
                self._problem(offset, None, f"MessageIndex record at byte {at} is {len(body)} bytes, too short")
                continue
            cid, nbytes = _U16_U32.unpack_from(body, 0)
            if nbytes % 16 or 6 + nbytes > len(body):
                self._problem(offset, cid, f"MessageIndex record at byte {at} says {nbytes} bytes of entries, "
                                           f"its body holds {len(body) - 6}")
                continue
            if cid in parsed:
                self._problem(offset, cid, f"a second MessageIndex record (at byte {at})")
                continue
            offsets[cid] = at
            pairs = np.frombuffer(body, dtype="<u8", count=nbytes // 8, offset=6)
            parsed[cid] = (pairs[0::2], pairs[1::2].view("<i8"))   # offsets as the walk's int64 positions
        self.chunks.append(ChunkFacts(offset, length, start_ns, end_ns, compression, compressed_size,
                                      uncompressed_size, offsets, index_length, n))
        if not index_records:
            return
        self.with_index += 1
        if len(parsed) == len(cids) and all(c in parsed for c in cids):   # one pass over the whole chunk
            if len(cids) == 1:
                idx_t, idx_off = parsed[cids[0]]
            else:
                idx_t = np.concatenate([parsed[c][0] for c in cids])
                idx_off = np.concatenate([parsed[c][1] for c in cids])
            if len(idx_off) == len(pos_all) and np.array_equal(idx_off, pos_all) and np.array_equal(idx_t, t_all):
                self.entries += len(idx_off)
                return
        present = set()
        for cid, pos, t in groups:
            present.add(cid)
            got = parsed.get(cid)
            if got is None:
                if cid not in offsets:
                    self._problem(offset, cid, f"no MessageIndex record for its {len(pos)} messages")
                continue
            self.entries += len(got[0])
            if len(got[1]) == len(pos) and np.array_equal(got[1], pos) and np.array_equal(got[0], t):
                continue
            self._problem(offset, cid, _differ(cid, got[0], got[1], pos, t, position, channel)
                          if len(self.problems) < _KEEP else "")      # only the first ones are named
        for cid in parsed:
            if cid not in present:
                self._problem(offset, cid, f"a MessageIndex record of {len(parsed[cid][0])} entries for a channel "
                                           f"with no message in the chunk")

    def check(self, channels: dict, complete: bool, damaged: int, chunks_seen: int, attachments: int,
              schemas: int):
        """(ok, detail) of the ``indexes`` check. ``channels``: id -> mcap Channel (for topics); ``complete``:
        the walk read the whole file (a ChunkIndex for a chunk not seen is then a forgery, and the statistics'
        counts can be compared); ``damaged``: chunks that failed their CRC; the data section's counts."""
        def where(offset, cid):
            at = f"{'chunk' if offset in self.chunk_offsets else 'record'} at byte {offset}"
            if cid is None:
                return at
            ch = channels.get(cid)
            return f"{at}, {ch.topic if ch is not None else 'channel'}[{cid}]"

        problems = [f"{where(o, c)}: {t}" for o, c, t in self.problems]
        n_problems = self.n_problems
        if 0 < self.with_index < len(self.chunks):
            bare = next(c.offset for c in self.chunks if not c.index_offsets and c.index_length == 0)
            problems.append(f"chunk at byte {bare}: no MessageIndex records, while {self.with_index} of the "
                            f"{len(self.chunks)} chunks have them")
            n_problems += 1
        parts = []
        if self.chunk_indexes:
            n = _compare_chunk_indexes(self, channels, complete, problems)
            n_problems += n
            parts.append(f"the summary's {len(self.chunk_indexes)} ChunkIndex records match the chunks")
        else:
            parts.append("no ChunkIndex records (not applicable)")
        if self.statistics is not None:
            n = _compare_statistics(self, channels, complete and not damaged, chunks_seen, attachments, schemas,
                                    problems)
            n_problems += n
            parts.append(f"Statistics ({sum(self.counts.values())} messages) match" if complete and not damaged
                         else "Statistics counts not compared (chunks damaged or not read)")
        else:
            parts.append("no Statistics record (not applicable)")
        if n_problems:
            shown = problems[:_KEEP]
            more = n_problems - len(shown)
            return False, "; ".join(shown) + (f"; and {more} more" if more > 0 else "")
        if self.with_index:
            head = (f"{self.with_index} chunks: their MessageIndex records list exactly their messages "
                    f"({self.entries} entries)")
        else:
            head = ("not applicable: the log has no message indexes (written without them); "
                    if self.chunks else "not applicable: no intact chunk; ")
        return True, head + ("; " if self.with_index else "") + "; ".join(parts)


def _differ(cid: int, idx_time: np.ndarray, idx_off: np.ndarray, pos: np.ndarray, t: np.ndarray,
            all_pos: np.ndarray, all_ch: np.ndarray) -> str:
    """The first way channel ``cid``'s MessageIndex entries (log times, offsets) differ from its messages
    (``pos``, ``t``; ``all_pos``/``all_ch``: every message of the chunk, file order)."""
    order = np.argsort(idx_off, kind="stable")
    off, tim = idx_off[order].astype(np.int64, copy=False), idx_time[order]
    if len(off) > 1:
        dup = np.flatnonzero(off[1:] == off[:-1])
        if len(dup):
            return f"MessageIndex lists offset {int(off[dup[0]])} twice"
    if len(off):
        j = np.minimum(np.searchsorted(all_pos, off), max(len(all_pos) - 1, 0))
        hit = (all_pos[j] == off) if len(all_pos) else np.zeros(len(off), bool)
        if not hit.all():
            k = int(np.flatnonzero(~hit)[0])
            return f"MessageIndex entry at offset {int(off[k])}: no Message record starts there"
        other = all_ch[j] != cid
        if other.any():
            k = int(np.flatnonzero(other)[0])
            return (f"MessageIndex entry at offset {int(off[k])} points at a message of channel "
                    f"{int(all_ch[j[k]])}")
    missing = np.setdiff1d(pos, off, assume_unique=True)
    if len(missing):
        k = int(np.searchsorted(pos, missing[0]))
        return (f"MessageIndex leaves out the message at offset {int(missing[0])} (log time {int(t[k])} ns; "
                f"{len(pos)} messages, {len(off)} entries)")
    bad = np.flatnonzero(tim != t)
    k = int(bad[0]) if len(bad) else 0
    return (f"MessageIndex gives log time {int(tim[k])} ns for the message at offset {int(off[k])}, "
            f"whose log time is {int(t[k])} ns")


_CI_FIELDS = ("chunk_length", "message_index_length", "compression", "compressed_size", "uncompressed_size",
              "message_start_time", "message_end_time")


def _compare_chunk_indexes(a: IndexAudit, channels: dict, complete: bool, problems: list) -> int:
    """Problems (appended to ``problems``; their count returned) between the chunks and the ChunkIndex records."""
    n = 0
    by_offset = {}
    for ci in a.chunk_indexes:
        if ci.chunk_start_offset in by_offset:
            problems.append(f"two ChunkIndex records for the chunk at byte {ci.chunk_start_offset}")
            n += 1
            continue
        by_offset[ci.chunk_start_offset] = ci
        if complete and ci.chunk_start_offset not in a.chunk_offsets:
            problems.append(f"ChunkIndex for a chunk at byte {ci.chunk_start_offset}: no chunk record starts there")
            n += 1
    for c in a.chunks:
        ci = by_offset.get(c.offset)
        if ci is None:
            problems.append(f"chunk at byte {c.offset}: no ChunkIndex record for it")
            n += 1
            continue
        have = {"chunk_length": c.length, "message_index_length": c.index_length, "compression": c.compression,
                "compressed_size": c.compressed_size, "uncompressed_size": c.uncompressed_size,
                "message_start_time": c.start_ns, "message_end_time": c.end_ns}
        for name in _CI_FIELDS:
            if getattr(ci, name) != have[name]:
                problems.append(f"chunk at byte {c.offset}: ChunkIndex {name} {getattr(ci, name)!r}, the chunk's "
                                f"{have[name]!r}")
                n += 1
                break
        else:
            listed = dict(ci.message_index_offsets)
            if listed != c.index_offsets:
                cid = next(k for k in sorted(set(listed) | set(c.index_offsets))
                           if listed.get(k) != c.index_offsets.get(k))
                ch = channels.get(cid)
                problems.append(f"chunk at byte {c.offset}: ChunkIndex puts the MessageIndex of "
                                f"{ch.topic if ch is not None else 'channel'}[{cid}] at byte {listed.get(cid)}, the "
                                f"file has it at {c.index_offsets.get(cid)}")
                n += 1
    return n


def _compare_statistics(a: IndexAudit, channels: dict, counted: bool, chunks_seen: int, attachments: int,
                        schemas: int, problems: list) -> int:
    """Problems between the Statistics record and what the file holds (counts only when ``counted``)."""
    st = a.statistics
    if not counted:
        return 0
    have = {"message_count": sum(a.counts.values()), "chunk_count": chunks_seen,
            "attachment_count": attachments, "metadata_count": a.metadata_records, "schema_count": schemas,
            "channel_count": len(channels),
            "message_start_time": a.t_min or 0, "message_end_time": a.t_max or 0}
    for name, want in have.items():
        if getattr(st, name) != want:
            problems.append(f"Statistics {name} {getattr(st, name)}, the file holds {want}")
            return 1
    listed = {int(k): int(v) for k, v in dict(st.channel_message_counts).items() if v}
    counts = {k: v for k, v in a.counts.items() if v}
    if listed != counts:
        cid = next(k for k in sorted(set(listed) | set(counts)) if listed.get(k) != counts.get(k))
        ch = channels.get(cid)
        problems.append(f"Statistics channel_message_counts {ch.topic if ch is not None else 'channel'}[{cid}] "
                        f"{listed.get(cid, 0)}, the chunks hold {counts.get(cid, 0)}")
        return 1
    return 0
