"""A whole MCAP log decoded into columns (``read_log``): per channel the log times and, for protobuf messages,
one numpy array per scalar field (using the schema stored in the file, so any self-describing protobuf log
reads); other protobuf channels as lazily decoded ``Messages``. Every reader of a log's signals (the audit, the
re-execution, ``twin identify LOG.mcap``, ``twin shadow`` of a record) goes through here; a damaged chunk raises
``DamagedLog`` (``fastreader``) saying what is lost. Knows MCAP and protobuf, nothing of the table or of Rerun.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .chunkwalk import ChunkData
from .fastreader import DamagedLog, check_data, iter_chunk_messages, iter_chunk_tables, read_summary
from .proto import double_message_layout, double_values
from ..errors import InputError

class ForeignEncoding(InputError, ValueError):
    """A channel whose messages are not protobuf with a protobuf schema (or not the schema a reader needs)."""


def check_encodings(channels: dict, schemas: dict, topics=None, expect: dict | None = None) -> None:
    """ForeignEncoding naming the topic, its message encoding and its schema for the first channel (of
    ``topics``, a predicate on the topic; all when None) that is not protobuf with a protobuf schema, or whose
    schema name differs from ``expect[topic]``."""
    for cid in sorted(channels):
        ch = channels[cid]
        if topics is not None and not topics(ch.topic):
            continue
        schema = schemas.get(ch.schema_id)
        name = schema.name if schema is not None else ""
        what = (f"message encoding {ch.message_encoding!r}, schema {name!r}" +
                (f" ({schema.encoding!r})" if schema is not None else " (no schema)"))
        if ch.message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
            raise ForeignEncoding(f"topic {ch.topic}: {what}; twin reads protobuf messages with a protobuf schema "
                                  f"(the encoding twin writes)")
        want = (expect or {}).get(ch.topic)
        if want is not None and name != want:
            raise ForeignEncoding(f"topic {ch.topic}: schema {name!r}, expected {want!r}")


@dataclass
class ChannelData:
    topic: str
    schema: str
    message_encoding: str = "protobuf"
    schema_encoding: str = "protobuf"
    times_ns: list = field(default_factory=list)
    messages: list = field(default_factory=list)
    columns: dict = field(default_factory=dict)     # field name -> np.ndarray (double-only messages)

    @property
    def times_s(self) -> np.ndarray:
        return np.asarray(self.times_ns, dtype=np.int64) / 1e9


@dataclass
class LogData:
    channels: dict            # channel id -> ChannelData
    metadata: dict

    def topic(self, name: str) -> list[ChannelData]:
        return [c for c in self.channels.values() if c.topic == name]

    def fmu(self, instance: str) -> ChannelData | None:
        found = self.topic(f"/fmu/{instance}")
        return found[0] if found else None


def read_log(path: Path, chunks: ChunkData | None = None) -> LogData:
    """Decode every message of a log (it must be readable: run ``twin verify --recover`` on a damaged one;
    a damaged chunk raises ``DamagedLog`` saying what is lost, never yields its messages).

    Channels that are not protobuf are kept undecoded (their ``message_encoding``/``schema_encoding`` say what
    they are; ``check_encodings`` refuses them by topic). /fmu/* channels whose messages are all doubles with
    every field present (what our logger writes) are decoded in one numpy pass; anything else goes through the
    protobuf classes built from the file's own schemas. Chunks are walked by ``chunkwalk.walk_chunk`` (the
    message indexes after each chunk as the hint). ``chunks``: the messages of the log's chunks already read
    by ``twin verify`` (``verify(path, on_chunk=chunks.add)``, which checked every CRC), so that they are not
    read again; the channels, schemas and metadata still come from the summary."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if chunks is None:
            check_data(path, summary)   # metadata outside the chunks is read only when the data-section CRC matches
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        if chunks is not None and summary is not None:
            return log_data(chunks, summary.channels, summary.schemas, metadata, path)
        if summary is not None and summary.chunk_indexes:
            data = ChunkData(double_channels(summary.channels, summary.schemas))
            for records, msgs in iter_chunk_tables(path, summary):
                data.add(records, msgs)
            return log_data(data, summary.channels, summary.schemas, metadata, path)
        channels: dict[int, ChannelData] = {}
        raw: dict[int, list] = {}
        schemas = {}
        fast = iter_chunk_messages(path, summary)
        if fast is not None:
            for cid, channel in summary.channels.items():
                sch = summary.schemas.get(channel.schema_id)
                channels[cid] = ChannelData(channel.topic, sch.name if sch is not None else "",
                                            channel.message_encoding, sch.encoding if sch is not None else "")
                raw[cid] = []
                schemas[cid] = sch
            try:
                for cid, log_time, data in fast:
                    channels[cid].times_ns.append(log_time)
                    raw[cid].append(data)
            except KeyError as exc:
                raise DamagedLog(f"{path}: a message on channel {exc}, which the summary does not list") from None
        else:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                ch = channels.get(channel.id)
                if ch is None:
                    ch = channels[channel.id] = ChannelData(channel.topic, schema.name if schema else "",
                                                            channel.message_encoding,
                                                            schema.encoding if schema else "")
                    raw[channel.id] = []
                    schemas[channel.id] = schema
                ch.times_ns.append(message.log_time)
                raw[channel.id].append(message.data)
    for cid, ch in channels.items():
        _decode(ch, schemas[cid], raw[cid])
    return LogData(channels, metadata)


def double_channels(channels: dict, schemas: dict) -> dict:
    """channel id -> field count of the /fmu/* channels that ``read_log`` decodes into columns (protobuf with a
    protobuf schema it can decode): what ``ChunkData(doubles=…)`` decodes chunk by chunk."""
    out = {}
    factory = DecoderFactory()
    for cid, channel in channels.items():
        sch = schemas.get(channel.schema_id)
        if not channel.topic.startswith("/fmu/") or channel.message_encoding != "protobuf" or sch is None or \
                sch.encoding != "protobuf":
            continue
        try:
            decoder = factory.decoder_for("protobuf", sch)
        except Exception:     # a schema that does not build: decoded (and refused) message by message
            continue
        if decoder is not None:
            n = len(decoder(b"").DESCRIPTOR.fields)
            if 1 <= n <= 2047:
                out[cid] = n
    return out


def chunk_data_for(path: Path) -> ChunkData:
    """An empty ``ChunkData`` that decodes the /fmu/* channels of the log's summary chunk by chunk (plain when
    the summary does not read: such a log fails ``twin verify``)."""
    try:
        summary = read_summary(path)
    except Exception:
        summary = None
    return ChunkData(double_channels(summary.channels, summary.schemas) if summary is not None else None)


def log_data(data: ChunkData, channels: dict, schemas: dict, metadata: dict, path) -> LogData:
    """``LogData`` of the messages ``data`` holds, on ``channels`` (id -> mcap Channel) with ``schemas``
    (id -> Schema); DamagedLog for a message on a channel they do not list."""
    unknown = sorted(set(data.channels()) - set(channels))
    if unknown:
        raise DamagedLog(f"{path}: a message on channel {unknown[0]}, which the summary does not list")
    out = {}
    for cid, channel in channels.items():
        sch = schemas.get(channel.schema_id)
        ch = out[cid] = ChannelData(channel.topic, sch.name if sch is not None else "", channel.message_encoding,
                                    sch.encoding if sch is not None else "")
        ch.times_ns = data.times(cid)
        parts = data.parts(cid)
        if any(p[0] == "values" for p in parts):
            _columns(ch, sch, parts)
        else:
            _decode(ch, sch, None, data.flat(cid))
        data.drop(cid)
    return LogData(out, metadata)


def _columns(ch: ChannelData, schema, parts: list) -> None:
    """Columns of an /fmu/* channel from ``ChunkData.parts``: chunks decoded as doubles, and chunks kept as
    bytes decoded by protobuf (what every message would give: the same doubles, 0.0 for a missing field)."""
    decoder = DecoderFactory().decoder_for("protobuf", schema)
    names = [f.name for f in decoder(b"").DESCRIPTOR.fields]
    blocks = []
    for p in parts:
        if p[0] == "values":
            blocks.append(p[1])
        else:
            _, flat, size = p
            raw, starts = flat.tobytes(), (np.cumsum(size) - size).tolist()
            msgs = [decoder(raw[a:a + n]) for a, n in zip(starts, size.tolist())]
            blocks.append(np.array([[getattr(m, n) for n in names] for m in msgs], dtype=float).reshape(
                len(msgs), len(names)))
    cols = np.empty((len(names), sum(len(b) for b in blocks)))   # one row per field: the columns, contiguous
    at = 0
    for b in blocks:
        cols[:, at:at + len(b)] = b.T
        at += len(b)
    ch.columns = {n: cols[j] for j, n in enumerate(names)}


class Messages(Sequence):
    """A channel's messages, decoded by protobuf when first asked for (all at once); ``raw`` gives their bytes
    (bytes back to back, start and size of each) without decoding."""

    def __init__(self, raw: tuple, decoder):
        self.raw = raw
        self._decoder = decoder
        self._decoded = None

    def __len__(self) -> int:
        return len(self.raw[2])

    def _all(self) -> list:
        if self._decoded is None:
            flat, starts, size = self.raw
            data = flat.tobytes()
            dec = self._decoder
            self._decoded = [dec(data[a:a + n]) for a, n in zip(starts.tolist(), size.tolist())]
        return self._decoded

    def __getitem__(self, i):
        return self._all()[i]

    def decode_one(self, i: int):
        """Message ``i`` decoded on its own (the others stay undecoded)."""
        if self._decoded is not None:
            return self._decoded[i]
        flat, starts, size = self.raw
        return self._decoder(flat[starts[i]:starts[i] + size[i]].tobytes())

    def __iter__(self):
        return iter(self._all())


def _decode(ch: ChannelData, schema, datas, flat=None) -> None:
    """Decode a channel's messages (``datas``: a list of bytes, or ``flat``: ``ChunkData.flat``'s bytes back to
    back with the start and size of each): /fmu/* into columns, others into ``Messages``."""
    if ch.message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
        return
    decoder = DecoderFactory().decoder_for("protobuf", schema)
    if decoder is None:
        return
    if datas is not None:
        flat = (np.frombuffer(b"".join(datas), dtype=np.uint8), np.cumsum([len(d) for d in datas], dtype=np.int64)
                - np.array([len(d) for d in datas], dtype=np.int64), np.array([len(d) for d in datas], np.int64))
    buf, starts, size = flat
    if ch.topic.startswith("/fmu/") and len(size):
        names = [f.name for f in decoder(buf[:size[0]].tobytes()).DESCRIPTOR.fields]
        uniform = int(size.min()) == int(size.max())
        cols = fast_doubles(buf.reshape(len(size), int(size[0])), len(names)) if uniform else None
        if cols is None:
            msgs = Messages(flat, decoder)
            cols = np.array([[getattr(m, n) for n in names] for m in msgs], dtype=float).reshape(len(msgs), -1)
        ch.columns = {n: np.ascontiguousarray(cols[:, j]) for j, n in enumerate(names)}
    else:
        ch.messages = Messages(flat, decoder)


def fast_doubles(datas, n_fields: int):
    """All messages (a list of bytes, or the rows of an (m, size) uint8 array) as an (m, n) array when each is
    exactly fields 1..n as doubles in order, every field present (``proto.double_values``), else None."""
    if not 1 <= n_fields <= 2047:
        return None
    width = len(double_message_layout(n_fields)[0])
    if isinstance(datas, np.ndarray):
        if datas.ndim != 2 or datas.shape[1] != width:
            return None
        buf = np.ascontiguousarray(datas).reshape(-1)
    else:
        if any(len(d) != width for d in datas):
            return None
        buf = np.frombuffer(b"".join(datas), dtype=np.uint8)
    return double_values(buf, 0, len(buf) // width if width else 0, width, n_fields)
