"""The Message records of a chunk as arrays, walked in whole runs of records instead of one record at a time.

A chunk's records form a chain: a record at byte p (opcode u8, length u64, body) is followed by the next one at
p + 9 + length, from byte 0 to the chunk's end. Walking that chain in Python costs ~1 µs per record, and a log
holds ~5000 messages per 1 MiB chunk. Here the walk takes a hint, the message offsets that the MessageIndex
records after the chunk list (``message_index_offsets``), and *checks* it: every hinted offset that holds a
Message record (opcode 5, a body of at least 22 bytes inside the chunk) gets its successor p + 9 + length in one
numpy pass, and a stretch of hinted records where each one's successor is the next hinted offset is one run of
the chain. From byte 0 the walk takes a whole run when the record it stands at starts one, and otherwise reads
that one record in Python (a Schema, a Channel, a message the hint left out), so every byte of the chunk is
covered by the chain from byte 0 exactly as by a record-by-record walk: the hint decides only how fast it goes.
A wrong or hostile hint (missing, extra, duplicated or out-of-range offsets, offsets inside other records) gives
the same messages, in the same order, with the same errors; without message indexes every record is read in
Python. The walk is bounded by the chunk's bytes and the hint's length, whatever they hold.

The fields of every message (channel, sequence, log time, publish time) are then read in one gather of its
31-byte record header. Knows MCAP only.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

_HEAD = struct.Struct("<BQ")
_U32 = struct.Struct("<I")
#: a Message record's header: opcode, record length, channel, sequence, log time, publish time (31 bytes)
HEADER_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                         ("pub", "<u8")])
_HEADER_BYTES = HEADER_DTYPE.itemsize
_MESSAGE = 0x05
_SCHEMA, _CHANNEL = 0x03, 0x04


@dataclass
class ChunkMessages:
    """Every Message record of a chunk's records, in file order, as arrays; the Schema and Channel records
    (opcode, body) in file order; ``runs`` and ``singles`` say how the walk went (records taken in runs of
    the hint, records read one by one)."""

    position: np.ndarray      # int64 byte offset of each Message record in the chunk's records
    channel: np.ndarray       # uint16
    sequence: np.ndarray      # uint32
    log_time: np.ndarray      # uint64 [ns]
    publish_time: np.ndarray  # uint64 [ns]
    length: np.ndarray        # uint64 body length (22 + data bytes)
    others: list = field(default_factory=list)
    runs: int = 0
    singles: int = 0
    _groups: list | None = field(default=None, repr=False)

    def by_channel(self) -> list:
        """[(channel id, positions, lengths, sequences, log times)] per channel, in the order of the ids, each
        channel's messages in file order (computed once, shared by verify and the audit's collection)."""
        if self._groups is None:
            ch = self.channel
            if not len(ch):
                self._groups = []
            elif ch.min() == ch.max():
                self._groups = [(int(ch[0]), self.position, self.length, self.sequence, self.log_time)]
            else:
                self._groups = []
                for cid in np.flatnonzero(np.bincount(ch)).tolist():
                    sel = ch == cid
                    self._groups.append((cid, self.position[sel], self.length[sel], self.sequence[sel],
                                         self.log_time[sel]))
        return self._groups


def index_offsets(bodies) -> np.ndarray:
    """The message offsets (uint64) that MessageIndex record bodies list (channel u16, entries length u32, then
    (log time u64, offset u64) pairs); a body that does not hold what it says contributes nothing (a hint only)."""
    parts = []
    for body in bodies:
        if len(body) < 6:
            continue
        (n,) = _U32.unpack_from(body, 2)
        if n % 16 or 6 + n > len(body):
            continue
        parts.append(np.frombuffer(body, dtype="<u8", count=n // 8, offset=6)[1::2])
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.uint64)


def windows(buf: np.ndarray, width: int) -> np.ndarray:
    """Every ``width``-byte window of ``buf`` (1-D uint8, ``len(buf) >= width``) as the rows of a read-only
    (len − width + 1, width) view: row p is bytes p … p + width − 1 (no copy)."""
    win = np.ndarray((len(buf) - width + 1, width), np.uint8, buf, 0, (1, 1))
    win.flags.writeable = False
    return win


def _headers(win: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The 31-byte headers at ``positions`` as a ``HEADER_DTYPE`` array (one row copy per record)."""
    return np.ascontiguousarray(win[positions]).view(HEADER_DTYPE).reshape(len(positions))


def walk_chunk(records: bytes, hint=None, parse_other=None) -> ChunkMessages:
    """The Message records of a chunk's uncompressed ``records`` (see the module docstring), ``hint``: candidate
    message offsets (any integer array, e.g. ``index_offsets``), or None. ``parse_other(opcode, body)`` is called
    on every Schema and Channel record in file order (its ValueError propagates, as a record-by-record walk would
    raise it there); other opcodes are stepped over. ValueError at the first record that is not one: a header cut
    off, opcode 0, a length past the chunk's end, a message shorter than its 22-byte header."""
    n = len(records)
    buf = np.frombuffer(records, dtype=np.uint8)
    win = windows(buf, _HEADER_BYTES) if n >= _HEADER_BYTES else None
    cand = np.zeros(0, dtype=np.int64)
    if hint is not None and win is not None and len(hint):
        h = np.asarray(hint)
        if h.dtype.kind not in "iu":
            raise TypeError("hint offsets must be integers")
        h = np.sort(h[(h >= 0) & (h <= n - _HEADER_BYTES)].astype(np.int64))
        cand = h[np.r_[True, h[1:] != h[:-1]]] if len(h) else h
    if len(cand):
        head = _headers(win, cand)
        room = (n - 9 - cand).astype(np.uint64)
        ok = (head["op"] == _MESSAGE) & (head["len"] >= 22) & (head["len"] <= room)
        if not ok.all():
            cand, head = cand[ok], head[ok]
    nxt = cand + 9 + head["len"].astype(np.int64) if len(cand) else cand
    # runs: cand[k], cand[k + 1], … each the successor of the one before; a run ends at a break
    breaks = np.flatnonzero(nxt[:-1] != cand[1:]) if len(cand) > 1 else np.zeros(0, dtype=np.int64)
    pieces, singles, others = [], [], []
    n_runs = n_singles = 0
    whole = False
    pos = 0
    n_cand = len(cand)
    k = 0
    while pos < n:
        if k < n_cand and cand[k] < pos:
            k = int(np.searchsorted(cand, pos))
        if k < n_cand and cand[k] == pos:
            b = int(np.searchsorted(breaks, k))
            end = int(breaks[b]) if b < len(breaks) else n_cand - 1
            if singles:
                pieces.append(np.array(singles, dtype=np.int64))
                singles = []
            whole = k == 0 and end == n_cand - 1 and not pieces
            pieces.append((k, end + 1))
            n_runs += 1
            pos = int(nxt[end])
            k = end + 1
            continue
        if n - pos < 9:
            raise ValueError(f"record header at byte {pos} of the chunk is cut off")
        op, ln = _HEAD.unpack_from(records, pos)
        if op == 0 or ln > n - pos - 9:
            raise ValueError(f"invalid record at byte {pos} of the chunk (opcode {op:#04x}, length {ln})")
        if op == _MESSAGE:
            if ln < 22:
                raise ValueError(f"message record at byte {pos} of the chunk is shorter than its header")
            singles.append(pos)
            n_singles += 1
        elif op in (_SCHEMA, _CHANNEL):
            body = records[pos + 9:pos + 9 + ln]
            if parse_other is not None:
                parse_other(op, body)
            others.append((op, body))
        pos += 9 + ln
    if whole and not singles:       # the hint was the chain (what the logger writes): its headers are read
        positions = cand
    else:
        if singles:
            pieces.append(np.array(singles, dtype=np.int64))
        parts = [cand[p[0]:p[1]] if isinstance(p, tuple) else p for p in pieces]
        positions = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        head = _headers(win, positions) if len(positions) else np.zeros(0, dtype=HEADER_DTYPE)
    return ChunkMessages(positions, head["ch"], head["seq"], head["log"], head["pub"], head["len"], others,
                         n_runs, n_singles)


class ChunkData:
    """Per channel, the log times and message data of the chunks given to ``add``, in file order.

    ``doubles`` (channel id -> field count): each chunk's messages of those channels are decoded at once when
    they are all laid out as ``proto.double_message_layout`` (``proto.double_values`` through strided views of
    the chunk's rows), so only the values are kept; a chunk where they
    are not is kept as bytes. Other channels' messages are kept as their data bytes back to back (a uint8
    array) with their sizes: one row copy per message when they all have one size, else rows as wide as the
    widest, cut to size. ``parts(cid)``: per chunk ("values", (k, n) float64) or ("bytes", flat, sizes);
    ``flat(cid)``: (bytes back to back, start of each, size of each) of a channel kept as bytes;
    ``messages(cid)``: a list of bytes."""

    def __init__(self, doubles: dict | None = None):
        self.doubles = dict(doubles or {})
        self._times: dict = {}
        self._data: dict = {}

    def add(self, records: bytes, msgs: ChunkMessages) -> None:
        from .proto import double_width

        buf = np.frombuffer(records, dtype=np.uint8)
        for cid, position, length, _seq, log_time in msgs.by_channel():
            pos = position + _HEADER_BYTES
            size = length.astype(np.int64) - 22
            self._times.setdefault(cid, []).append(log_time)
            parts = self._data.setdefault(cid, [])
            n = self.doubles.get(cid)
            lo, hi = int(size.min()), int(size.max())
            if n is not None and lo == hi == double_width(n):
                values = _double_runs(buf, pos, lo, n)
                if values is not None:
                    parts.append(("values", values))
                    continue
            if lo == hi:
                flat = np.ascontiguousarray(windows(buf, lo)[pos]).reshape(-1) if lo else np.zeros(0, np.uint8)
            else:   # rows as wide as the widest, cut to each one's size (the last rows padded: past the end)
                inside = pos + hi <= len(buf)
                rows = np.zeros((len(pos), hi), np.uint8)
                rows[inside] = windows(buf, hi)[pos[inside]]
                for i in np.flatnonzero(~inside).tolist():
                    rows[i, :len(buf) - pos[i]] = buf[pos[i]:]
                flat = rows[np.arange(hi) < size[:, None]]
            parts.append(("bytes", flat, size))

    def channels(self) -> list[int]:
        return list(self._times)

    def times(self, cid: int):
        """Log times [ns]: an int64 array, or a list of ints when one is beyond int64 (a hostile log)."""
        parts = self._times.get(cid, [])
        t = np.concatenate(parts) if parts else np.zeros(0, np.uint64)
        if len(t) and int(t.max()) > 2 ** 63 - 1:
            return t.tolist()
        return t.astype(np.int64)

    def parts(self, cid: int) -> list:
        return self._data.get(cid, [])

    def flat(self, cid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = self._data.get(cid, [])
        if any(p[0] != "bytes" for p in parts):
            raise ValueError(f"channel {cid} was decoded chunk by chunk (``parts``)")
        if not parts:
            return np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64)
        flat = np.concatenate([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        size = np.concatenate([p[2] for p in parts]) if len(parts) > 1 else parts[0][2]
        return flat, np.cumsum(size) - size, size

    def messages(self, cid: int) -> list:
        flat, starts, size = self.flat(cid)
        raw = flat.tobytes()
        return [raw[a:a + n] for a, n in zip(starts.tolist(), size.tolist())]

    def drop(self, cid: int) -> None:
        self._times.pop(cid, None)
        self._data.pop(cid, None)


def _double_runs(buf: np.ndarray, pos: np.ndarray, width: int, n_fields: int) -> np.ndarray | None:
    """``proto.double_values`` of the messages at ``pos`` (each ``width`` bytes): the rows copied once (one
    row copy each), then read through strided views; None when one is not of the layout."""
    from .proto import double_values

    return double_values(np.ascontiguousarray(windows(buf, width)[pos]).reshape(-1), 0, len(pos), width, n_fields)
