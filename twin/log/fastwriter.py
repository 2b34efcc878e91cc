"""mcap's ``Writer`` with a faster per-message path and a one-buffer path for a whole co-simulation step.

mcap 1.6.0 spends ~9 µs per message in Python (a dataclass, five ``struct.pack`` calls and two seeks) and ~2 µs
per message index entry when it closes a chunk (two ``struct.pack`` calls per entry); a run writes seven
messages per 1 ms step. Here, through the writer's own (name-mangled) state:

- ``add_message`` appends the same Message record with one ``struct.pack`` and updates the same statistics,
  chunk message indexes and chunk-size check as the original;
- ``add_step`` adds one step's messages (one per channel, publish time = log time) in one call;
- ``add_block`` adds the fixed-size messages of a ``StepBlock`` (records laid out once; per step one numpy
  scatter of the values and of the (sequence, log time, publish time) fields, one write), then variable ones;
- ``add_rows`` adds k steps laid out by ``StepBlock.fill_rows`` (the block's records and fixed-width "tail"
  messages such as /tf, one row per step): each run of steps up to a chunk's end is one slice, one write;
- the open chunk's message indexes are kept per channel (``_MessageIndexEntries``: a run of steps of
  ``add_rows`` is one numpy array of (log time, offset) pairs, not a tuple per message); closing a chunk writes
  each channel's MessageIndex record in one piece; ``zstd_level`` picks the chunk compression level (mcap's
  default, 3, unless given).

Chunks, CRCs, indexes and summary are mcap's records. With the default level the bytes are identical to the
original's (a test writes the same messages both ways), message indexes included: after each chunk one
MessageIndex record per channel of the chunk, in the order of the channels' first message in it, entries in file
order, and the chunk index's ``message_index_offsets`` / ``message_index_length`` pointing at them, as mcap
writes them. ``pyproject.toml`` pins mcap to the version this was checked against. ``add_step``/``add_block``
check the chunk size once per step, so chunks end between steps.
"""
from __future__ import annotations

import io
import struct
import zlib
from itertools import chain

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex
from mcap.writer import CompressionType, IndexType, Writer

_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_TIMES = struct.Struct("<IQQ")     # sequence, log_time, publish_time: bytes 11..31 of a Message record
_INDEX_HEADER = struct.Struct("<BQHI")
#: a Message record's header (opcode, record length, channel, sequence, log time, publish time), packed: 31 bytes
_HEADER_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                          ("pub", "<u8")])
_TIMES_DTYPE = np.dtype([("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")])


def _widen(holder, first: bool, t: int) -> None:
    """Extend ``holder``'s message_start_time/message_end_time to include t (mcap's bookkeeping)."""
    if first or t < holder.message_start_time:
        holder.message_start_time = t
    if t > holder.message_end_time:
        holder.message_end_time = t


class _MessageIndexEntries:
    """One channel's message index in the open chunk: its (log time, offset in the chunk's records) pairs in file
    order, appended one by one (``append``) or as a run of equally spaced messages (``add_run``, one array);
    ``packed`` gives the record's entries (little-endian u64 pairs), what mcap's ``MessageIndex.write`` writes
    after the record's header."""

    __slots__ = ("channel_id", "_parts", "_flat", "count")

    def __init__(self, channel_id: int):
        self.channel_id = channel_id
        self._parts = []    # packed entries (uint64 arrays) of the runs and of the singles before them, in order
        self._flat = []     # singles since the last run: log time, offset, log time, offset, ...
        self.count = 0

    def append(self, log_time: int, offset: int) -> None:
        self._flat += (log_time, offset)
        self.count += 1

    def add_run(self, log_times: np.ndarray, first_offset: int, spacing: int) -> None:
        """Messages at ``first_offset``, ``first_offset + spacing``, ... with these log times (uint64 array)."""
        n = len(log_times)
        if self._flat:
            self._parts.append(np.array(self._flat, dtype="<u8"))
            self._flat = []
        pairs = np.empty((n, 2), dtype="<u8")
        pairs[:, 0] = log_times
        pairs[:, 1] = np.arange(first_offset, first_offset + n * spacing, spacing, dtype="<u8")
        self._parts.append(pairs.ravel())
        self.count += n

    def packed(self) -> bytes:
        if not self._parts:
            return struct.pack(f"<{len(self._flat)}Q", *self._flat)
        parts = self._parts + ([np.array(self._flat, dtype="<u8")] if self._flat else [])
        return np.concatenate(parts).tobytes() if len(parts) > 1 else parts[0].tobytes()


class StepBlock:
    """The Message records of one step's fixed-size messages, one per channel, back to back in one buffer.

    ``payloads[k]`` = (template bytes of channel k's message, offsets of its 8-byte little-endian doubles in
    the template); the doubles of all messages are given in that order to ``fill``.
    """

    def __init__(self, channels: list[int], payloads: list[tuple[bytes, list[int]]]):
        if len(channels) != len(payloads):
            raise ValueError("one payload layout per channel")
        buf, starts, value_pos = bytearray(), [], []
        for ch, (template, offsets) in zip(channels, payloads):
            starts.append(len(buf))
            buf += _MESSAGE_HEADER.pack(Opcode.MESSAGE, 22 + len(template), ch, 0, 0, 0)
            value_pos += [len(buf) + o for o in offsets]
            buf += template
        self.channels = list(channels)
        self.starts = starts
        self.n_values = len(value_pos)
        self._buf = buf
        self._u8 = np.frombuffer(buf, dtype=np.uint8)
        self._values_at = (np.asarray(value_pos, dtype=np.intp)[:, None] + np.arange(8)).ravel()
        self._times_at = np.asarray(starts, dtype=np.intp)[:, None] + 11 + np.arange(20)   # (messages, 20)
        self._uint8 = np.uint8
        self._row_bufs = {}   # (tail channels, tail widths) -> the (k, width) rows of the last fill_rows
        self.size = len(buf)
        # the value positions as runs of equal spacing (9 bytes apart for 1-byte keys, 10 for 2-byte ones):
        # (first value, count, byte position, spacing); ``fill_rows`` writes each run as one strided float64 view
        runs = []
        for j, pos in enumerate(value_pos):
            if runs:
                j0, n, p0, gap = runs[-1]
                if n == 1 and pos - p0 >= 8:
                    runs[-1] = (j0, 2, p0, pos - p0)
                    continue
                if n > 1 and pos == p0 + n * gap:
                    runs[-1] = (j0, n + 1, p0, gap)
                    continue
            runs.append((j, 1, pos, 8))
        self._runs = runs

    def fill_rows(self, rows: np.ndarray, log_times, sequences, tails=()) -> np.ndarray:
        """The block of k steps at once: row i of the result is ``fill(rows[i], log_times[i], sequences[i])``,
        followed by one Message record per ``tails`` entry (channel, data): ``data`` is (k, w) uint8, the message
        of that channel in each step, w bytes in every step (same sequence and times as the block's).

        The result is a view of a buffer kept for the next call with the same tail layout: write it before then.
        """
        k = len(rows)
        widths = []
        for ch, data in tails:
            if np.ndim(data) != 2 or len(data) != k or np.asarray(data).dtype != np.uint8:
                raise ValueError("a tail is a (k, w) uint8 array of k messages of w bytes")
            widths.append(data.shape[1])
        key = (tuple(ch for ch, _ in tails), tuple(widths))
        size = self.size
        width = size + sum(31 + w for w in widths)
        buf = self._row_bufs.get(key)
        if buf is None or len(buf) < k:
            if len(self._row_bufs) >= 64:   # a few layouts recur (timestamp varint lengths): a bound on memory
                self._row_bufs.clear()
            buf = np.zeros((max(k, 1), width), dtype=np.uint8)
            buf[:, :size] = self._u8
            off = size
            for (ch, _), w in zip(tails, widths):
                head = np.zeros(1, dtype=_HEADER_DTYPE)
                head["op"], head["len"], head["ch"] = Opcode.MESSAGE, 22 + w, ch
                buf[:, off:off + 31] = head.view(np.uint8)
                off += 31 + w
            self._row_bufs[key] = buf
        out = buf[:k]
        r = np.ascontiguousarray(rows, dtype="<f8")
        if r.shape != (k, self.n_values):
            raise ValueError(f"expected ({k}, {self.n_values}) values, got {r.shape}")
        for j0, n, pos, gap in self._runs:   # unaligned strided views: a copy of doubles, not a byte scatter
            np.ndarray((k, n), "<f8", buf, pos, (width, gap))[...] = r[:, j0:j0 + n]
        times = np.empty(k, dtype=_TIMES_DTYPE)
        times["seq"] = sequences
        times["log"] = log_times
        times["pub"] = log_times
        t20 = times.view(np.uint8).reshape(k, 20)
        out[:, self._times_at] = t20.reshape(k, 1, 20)
        off = size
        for (_, data), w in zip(tails, widths):
            out[:, off + 11:off + 31] = t20
            out[:, off + 31:off + 31 + w] = data
            off += 31 + w
        return out

    def fill(self, values, log_time: int, sequence: int) -> bytes:
        """The block's bytes with these values, sequence and log time (= publish time)."""
        u8 = self._u8
        if type(values) is np.ndarray and values.dtype == np.float64 and values.flags.c_contiguous:
            u8[self._values_at] = values.view(self._uint8)
        else:
            u8[self._values_at] = np.ascontiguousarray(values, dtype="<f8").view(np.uint8)
        u8[self._times_at] = np.frombuffer(_MESSAGE_TIMES.pack(sequence, log_time, log_time), dtype=self._uint8)
        return bytes(self._buf)


class _ReusedBuffer(io.BytesIO):
    """The ``BytesIO`` that mcap's record builders write into, kept from chunk to chunk.

    mcap starts a fresh ``BytesIO`` for every chunk and every flush; the pages of ~1.3 MiB of new memory per chunk
    are then faulted in while the chunk fills (~0.4 page faults and ~0.8 µs of system time per step of a 1 kHz
    log). This one is rewound instead (``clear``): writes (C, as ``BytesIO``'s) go over the old bytes in memory
    already mapped. The contents are the bytes before the position (records are appended; mcap seeks back only to
    patch a record's length, and returns): ``getvalue`` gives them as a memoryview, to release before the next
    write.
    """

    def getvalue(self) -> memoryview:
        return self.getbuffer()[:self.tell()]

    def clear(self) -> None:
        self.seek(0)


class FastWriter(Writer):
    def __init__(self, *args, zstd_level: int = 3, **kwargs):
        super().__init__(*args, **kwargs)
        # one buffer each for the chunk being built and for the records on their way to the stream, reused
        # (``_Writer__flush`` and ``_Writer__finalize_chunk`` below empty them instead of replacing them)
        self._Writer__record_builder._buffer = _ReusedBuffer()
        cb = self._Writer__chunk_builder
        if cb is not None:
            cb.record_writer._buffer = _ReusedBuffer()
        self._zstd_level = int(zstd_level)
        self._zstd = None
        self._message_indexes = bool(self._Writer__index_types & IndexType.MESSAGE)
        self.before_write = None   # called before any record is added: a caller's batched steps go in first

    def chunk_room(self) -> int:
        """Bytes the open chunk takes before it reaches the chunk size (it is written after the step, or the
        record, that crosses it); a very large number when the writer does not chunk."""
        cb = self._Writer__chunk_builder
        if cb is None:
            return 1 << 62
        return self._Writer__chunk_size - cb.record_writer._buffer.tell()

    def _drain(self) -> None:
        if self.before_write is not None:
            self.before_write()

    def add_attachment(self, *args, **kwargs):
        self._drain()
        return super().add_attachment(*args, **kwargs)

    def add_metadata(self, *args, **kwargs):
        self._drain()
        return super().add_metadata(*args, **kwargs)

    def register_channel(self, *args, **kwargs):
        self._drain()
        return super().register_channel(*args, **kwargs)

    def register_schema(self, *args, **kwargs):
        self._drain()
        return super().register_schema(*args, **kwargs)

    def finish(self):
        self._drain()
        return super().finish()

    def add_rows(self, block: StepBlock, filled: np.ndarray, log_times, sequences, channels=()) -> None:
        """k steps at once: step i is row ``filled[i]`` of ``block.fill_rows`` (the block's messages, then one for
        each of ``channels``, the tails' channels in order); the same records, statistics, indexes and chunk
        boundaries as k ``add_block``. Every row has the same width, so each run of steps up to a chunk's end is one
        slice of ``filled``, written at once."""
        cb = self._Writer__chunk_builder
        if cb is None:
            raise ValueError("add_rows needs a chunked writer")
        k = len(log_times)
        if not k:
            return
        if filled.ndim != 2 or len(filled) != k or filled.strides != (filled.shape[1], 1) or len(sequences) != k:
            raise ValueError("filled rows must be the C-contiguous (k, width) result of fill_rows")
        width = filled.shape[1]
        starts = list(block.starts)   # each message's offset in a row: the block's, then the tails' (their lengths
        off = block.size              # read from the records themselves)
        for _ in channels:
            if off + 9 > width:
                raise ValueError("filled rows hold fewer tail messages than channels")
            starts.append(off)
            off += 9 + int.from_bytes(filled[0, off + 1:off + 9].tobytes(), "little")
        if off != width:
            raise ValueError("filled rows are not the block and one tail message per channel")
        st = self._Writer__statistics
        _widen(st, st.message_count == 0, min(log_times))
        _widen(st, False, max(log_times))
        mv = memoryview(filled).cast("B")
        chans = list(chain(block.channels, channels))
        n = len(chans)
        limit = self._Writer__chunk_size
        index_on = self._message_indexes
        times = np.asarray(log_times, dtype="<u8") if index_on else None
        first = 0
        while first < k:
            buf = cb.record_writer._buffer
            pos = buf.tell()
            # steps first..last go in this chunk; the first step after which it holds more than ``limit`` ends it
            fit = (limit - pos) // width
            last = min(first + max(fit, 0), k - 1)
            if index_on:   # one run per channel: its message of each step, ``width`` bytes apart
                indices = cb.message_indices
                run = times[first:last + 1]
                for ch, start in zip(chans, starts):
                    index = indices.get(ch)
                    if index is None:
                        index = indices[ch] = _MessageIndexEntries(ch)
                    index.add_run(run, pos + start, width)
            self._add_steps(cb, buf, mv[first * width:(last + 1) * width], log_times[first:last + 1], n)
            crossed = pos + (last + 1 - first) * width > limit
            first = last + 1
            if crossed:
                self._Writer__finalize_chunk()
        counts = st.channel_message_counts
        for ch in chans:
            counts[ch] += k
        st.message_count += n * k

    @staticmethod
    def _add_steps(cb, buf, data, log_times, n: int) -> None:
        """Write the records of consecutive steps (``data``) in one call and do the chunk's bookkeeping of those
        steps (the same start/end times and message count as step by step)."""
        lo, hi = min(log_times), max(log_times)
        if cb.num_messages == 0 or lo < cb.message_start_time:
            cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi
        cb.num_messages += n * len(log_times)
        buf.write(data)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0):
        self._drain()
        cb = self._Writer__chunk_builder
        if cb is None:  # unchunked files: the original path
            return super().add_message(channel_id, log_time, data, publish_time, sequence)
        st = self._Writer__statistics
        _widen(st, st.message_count == 0, log_time)
        _widen(cb, cb.num_messages == 0, log_time)
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _MessageIndexEntries(channel_id)
        buf = cb.record_writer._buffer
        index.append(log_time, buf.tell())
        cb.num_messages += 1
        buf.write(_MESSAGE_HEADER.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        self._Writer__maybe_finalize_chunk()

    def add_step(self, channels, log_time: int, datas, sequence: int) -> None:
        """Add one message per channel (same time and sequence): the per-step batch of a co-simulation log."""
        self.add_block(None, None, log_time, sequence, channels, datas)

    def add_block(self, block: StepBlock | None, values, log_time: int, sequence: int, channels=(), datas=()) -> None:
        """Add ``block`` filled with ``values`` (if given), then one message per (channel, data), all with this
        log time (= publish time) and sequence; then the chunk-size check."""
        self._drain()
        cb = self._Writer__chunk_builder
        if cb is None:
            if block is not None:
                raise ValueError("add_block needs a chunked writer")
            for ch, data in zip(channels, datas):
                Writer.add_message(self, ch, log_time, data, log_time, sequence)
            return
        st = self._Writer__statistics
        _widen(st, st.message_count == 0, log_time)
        _widen(cb, cb.num_messages == 0, log_time)
        counts = st.channel_message_counts
        indices = cb.message_indices
        buf = cb.record_writer._buffer
        write = buf.write
        pos = buf.tell()
        n = 0
        if block is not None:
            for ch, start in zip(block.channels, block.starts):
                counts[ch] += 1
                index = indices.get(ch)
                if index is None:
                    index = indices[ch] = _MessageIndexEntries(ch)
                index.append(log_time, pos + start)
            data = block.fill(values, log_time, sequence)
            write(data)
            pos += len(data)
            n += len(block.channels)
        pack = _MESSAGE_HEADER.pack
        for ch, data in zip(channels, datas):
            counts[ch] += 1
            index = indices.get(ch)
            if index is None:
                index = indices[ch] = _MessageIndexEntries(ch)
            index.append(log_time, pos)
            write(pack(Opcode.MESSAGE, 22 + len(data), ch, sequence, log_time, log_time))
            write(data)
            pos += 31 + len(data)
            n += 1
        st.message_count += n
        cb.num_messages += n
        self._Writer__maybe_finalize_chunk()

    def _compress(self, data: bytes) -> tuple[str, bytes]:
        compression = self._Writer__compression
        if compression == CompressionType.ZSTD:
            if self._zstd is None:
                import zstandard

                self._zstd = zstandard.ZstdCompressor(level=self._zstd_level)
            return "zstd", self._zstd.compress(data)
        if compression == CompressionType.LZ4:
            import lz4.frame

            return "lz4", lz4.frame.compress(data)
        return "", data

    def _Writer__flush(self):
        """mcap's ``__flush`` (the records built so far go to the stream, into the data-section CRC), with the
        record builder's buffer emptied for reuse instead of replaced."""
        buf = self._Writer__record_builder._buffer
        data = buf.getvalue()
        try:
            if self._Writer__enable_data_crcs:
                self._Writer__data_section_crc = zlib.crc32(data, self._Writer__data_section_crc)
            self._Writer__stream.write(data)
        finally:   # released even when the write fails (a full disk): the buffer takes writes again
            data.release()
        buf.clear()

    def _Writer__finalize_chunk(self):
        """mcap's ``__finalize_chunk`` (same records, same order), each message index packed in one call, the
        chunk's buffer emptied for reuse."""
        cb = self._Writer__chunk_builder
        if not cb or cb.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        chunk_buf = cb.record_writer._buffer
        chunk_data = chunk_buf.getvalue()
        rb = self._Writer__record_builder
        stream = self._Writer__stream
        try:
            compression, compressed = self._compress(chunk_data)
            chunk = Chunk(compression=compression, data=compressed, message_start_time=cb.message_start_time,
                          message_end_time=cb.message_end_time,
                          uncompressed_crc=zlib.crc32(chunk_data) if self._Writer__enable_crcs else 0,
                          uncompressed_size=len(chunk_data))
            self._Writer__flush()
            chunk_start = stream.tell()
            chunk.write(rb)
            compressed_size = len(compressed)
            chunk.data = compressed = b""
        finally:   # (an uncompressed chunk's data is this view: written to ``rb`` just above)
            chunk_data.release()
        chunk_buf.clear()
        chunk_index = ChunkIndex(message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
                                 chunk_start_offset=chunk_start, chunk_length=rb.count, message_index_offsets={},
                                 message_index_length=0, compression=chunk.compression,
                                 compressed_size=compressed_size, uncompressed_size=chunk.uncompressed_size)
        self._Writer__flush()
        index_start = stream.tell()
        if self._message_indexes:
            for ch, index in cb.message_indices.items():   # mcap's ``MessageIndex.write``, one piece per channel
                chunk_index.message_index_offsets[ch] = index_start + rb.count
                n = index.count
                rb.write(_INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, ch, 16 * n))
                rb.write(index.packed())
        chunk_index.message_index_length = rb.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(chunk_index)
        cb.message_end_time = 0   # ``ChunkBuilder.reset`` without replacing its buffer
        cb.message_indices.clear()
        cb.message_start_time = 0
        cb.num_messages = 0
