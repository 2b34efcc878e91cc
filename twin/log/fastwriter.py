"""mcap's ``Writer`` with a faster ``add_message``.

mcap 1.6.0 spends ~9 µs per message in Python (a dataclass, five ``struct.pack`` calls and two seeks); a run
writes seven messages per 1 ms step. ``FastWriter.add_message`` appends the same Message record with one
``struct.pack`` and updates the same statistics, chunk message indexes and chunk-size check as the original,
through the writer's own (name-mangled) state. Everything else (chunks, compression, CRCs, indexes, summary)
is mcap's code. The bytes are identical to the original's (a test writes the same messages both ways), and
``pyproject.toml`` pins mcap to the version this was checked against. ``add_step`` adds one step's messages
(one per channel, publish time = log time) in one call; it checks the chunk size once per step, so chunks end
between steps.
"""
from __future__ import annotations

import struct

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

_MESSAGE_HEADER = struct.Struct("<BQHIQQ")


def _widen(holder, first: bool, t: int) -> None:
    """Extend ``holder``'s message_start_time/message_end_time to include t (mcap's bookkeeping)."""
    if first or t < holder.message_start_time:
        holder.message_start_time = t
    if t > holder.message_end_time:
        holder.message_end_time = t


class FastWriter(Writer):
    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0):
        cb = self._Writer__chunk_builder
        if cb is None:  # unchunked files: the original path
            return super().add_message(channel_id, log_time, data, publish_time, sequence)
        st = self._Writer__statistics
        _widen(st, st.message_count == 0, log_time)
        _widen(cb, cb.num_messages == 0, log_time)
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        index = cb.message_indices.get(channel_id)
        if not index:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEADER.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        self._Writer__maybe_finalize_chunk()

    def add_step(self, channels, log_time: int, datas, sequence: int) -> None:
        """Add one message per channel (same time and sequence): the per-step batch of a co-simulation log."""
        st = self._Writer__statistics
        cb = self._Writer__chunk_builder
        if cb is None:
            for ch, data in zip(channels, datas):
                Writer.add_message(self, ch, log_time, data, log_time, sequence)
            return
        _widen(st, st.message_count == 0, log_time)
        _widen(cb, cb.num_messages == 0, log_time)
        counts = st.channel_message_counts
        indices = cb.message_indices
        buf = cb.record_writer._buffer
        pack = _MESSAGE_HEADER.pack
        write = buf.write
        pos = buf.tell()
        n = 0
        for ch, data in zip(channels, datas):
            counts[ch] += 1
            index = indices.get(ch)
            if not index:
                index = indices[ch] = MessageIndex(channel_id=ch, records=[])
            index.records.append((log_time, pos))
            header = pack(Opcode.MESSAGE, 22 + len(data), ch, sequence, log_time, log_time)
            write(header)
            write(data)
            pos += 31 + len(data)
            n += 1
        st.message_count += n
        cb.num_messages += n
        self._Writer__maybe_finalize_chunk()
