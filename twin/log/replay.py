"""MCAP log → Rerun recording, streamed in bounded memory with ``rr.send_columns`` (one call per entity and
batch, never ``rr.log`` per sample).

``read_log`` decodes a whole log into columns: per channel the log times and, for protobuf messages, one numpy
array per scalar field (using the schema stored in the file, so any self-describing protobuf log reads).

``write_recording`` streams instead: it reads the log chunk by chunk (``fastreader.iter_chunk_batches``), keeps
the per-step channels (/fmu/*, /tf) aligned on common step times, thins them with a ``Decimator`` (``every``
N-th step, or the first step in each 1/``rate_hz`` interval: an exact grid when the step divides it; the
run's last step is always kept) and sends each batch on the ``sim_time`` timeline in integer nanoseconds
(exactly the MCAP log_time): every /fmu/<instance> field as a scalar series under the entity root the caller
maps the instance to, /tf as Transform3D, /events as TextLog (never thinned), /params as one TextDocument per
instance and session, the metadata records as a static TextDocument at /run. The caller's ``scene`` gets every
aligned batch (``scene.batch(rec, batch)``), the metadata (``scene.start(rec, metadata)``) and, for the
instances it lists in ``full_rate_instances``, every step (``scene.full_rate``). Memory holds one
chunk (~1 MiB of records) plus the viewer's write buffer, whatever the log's length. Knows MCAP and Rerun,
nothing of the table.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .chunkwalk import ChunkData
from .fastreader import (DamagedLog, check_data, iter_chunk_batches, iter_chunk_messages, iter_chunk_tables,
                         read_summary)
from .proto import double_message_layout, double_values
from .rrd_file import RrdFile

LOG_LEVELS = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


class ForeignEncoding(ValueError):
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
        cols = _fast_doubles(buf.reshape(len(size), int(size[0])), len(names)) if uniform else None
        if cols is None:
            msgs = Messages(flat, decoder)
            cols = np.array([[getattr(m, n) for n in names] for m in msgs], dtype=float).reshape(len(msgs), -1)
        ch.columns = {n: np.ascontiguousarray(cols[:, j]) for j, n in enumerate(names)}
    else:
        ch.messages = Messages(flat, decoder)


def _fast_doubles(datas, n_fields: int):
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


class Decimator:
    """Which rows of a per-step channel to keep: every ``every``-th row, or (``rate_hz``) the first row in each
    interval [k/rate, (k+1)/rate). Keeps its state across batches."""

    def __init__(self, every: int = 1, rate_hz: float | None = None):
        if every < 1:
            raise ValueError("every must be >= 1")
        if rate_hz is not None and not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise ValueError("rate must be a positive number of Hz")
        self.every = int(every)
        self.period_ns = int(round(1e9 / rate_hz)) if rate_hz else None
        self._count = 0
        self._last_bucket = None

    def keep(self, times_ns: np.ndarray) -> np.ndarray:
        t = np.asarray(times_ns, dtype=np.int64)
        if self.period_ns is None:
            idx = self._count + np.arange(len(t))
            self._count += len(t)
            return idx % self.every == 0
        bucket = t // self.period_ns
        prev = np.concatenate([[self._last_bucket if self._last_bucket is not None else bucket[0] - 1], bucket[:-1]]) \
            if len(t) else bucket
        if len(t):
            self._last_bucket = int(bucket[-1])
        return bucket != prev


@dataclass
class Batch:
    """Aligned per-step rows of one stretch of the log: for each /fmu instance its times [ns] and columns, and the
    /tf rows; ``last`` is True for the batch holding the log's final step."""

    fmu: dict                 # instance -> (times_ns int64 array, {field: float array})
    last: bool = False


def time_column(times_ns):
    import rerun as rr

    return rr.TimeColumn("sim_time", duration=np.asarray(times_ns, dtype=np.int64).astype("timedelta64[ns]"))


def _metadata_text(metadata: dict) -> str:
    """The log's metadata records as markdown (values exactly as stored)."""
    lines = ["# Run metadata", ""]
    for name, record in metadata.items():
        lines += [f"## {name}", "", "| key | value |", "|---|---|"]
        lines += [f"| `{k}` | {str(v).replace('|', '&#124;')} |" for k, v in record.items()]
        lines.append("")
    return "\n".join(lines)


def write_recording(path: Path, out_rrd: Path, entity_root: dict, application_id: str = "hltst-twin",
                    scene=None, blueprint=None, recording_id: str | None = None, every: int = 1,
                    rate_hz: float | None = None, flush_rows: int = 5_000) -> dict:
    """Stream the log at ``path`` into ``out_rrd``; ``entity_root`` maps an FMU instance to its entity path
    (default /fmu/<instance>; ``None``: its columns go to the scene only). Kept rows are sent in batches of up to
    ``flush_rows`` steps (few large Rerun chunks keep the .rrd small; memory stays bounded). ``out_rrd`` appears
    whole or not at all: a write error (a full disk) raises an OSError naming it within one batch, and nothing is
    left (``rrd_file.RrdFile``). Returns message counts read and rows sent per topic."""
    import rerun as rr

    path = Path(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        check_data(path, summary)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    channels = summary.channels
    schemas = summary.schemas
    check_encodings(channels, schemas)   # a channel it cannot decode would be dropped without a word
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)   # one timeline, sim_time: no wall clock in the recording
    out = RrdFile(rec, Path(out_rrd), blueprint)   # whole or not at all, in bounded time (rrd_file.py)
    try:
        counts = _stream(rec, out, path, summary, metadata, entity_root, scene, every, rate_hz, flush_rows)
        out.commit()
    except BaseException:
        out.abort()
        raise
    return counts


def _stream(rec, out, path, summary, metadata, entity_root, scene, every, rate_hz, flush_rows) -> dict:
    import rerun as rr

    factory = DecoderFactory()
    channels = summary.channels
    schemas = summary.schemas
    topic = {cid: ch.topic for cid, ch in channels.items()}
    decoders = {cid: factory.decoder_for("protobuf", schemas[ch.schema_id]) if ch.schema_id in schemas else None
                for cid, ch in channels.items()}
    schema_name = {cid: schemas[ch.schema_id].name if ch.schema_id in schemas else "" for cid, ch in channels.items()}
    per_step = [cid for cid in channels if topic[cid].startswith(("/fmu/", "/tf")) and decoders[cid] is not None]
    fields = {}
    rec.log("/run", rr.TextDocument(_metadata_text(metadata), media_type=rr.MediaType.MARKDOWN), static=True)
    if scene is not None:
        scene.start(rec, metadata)
    dec = {cid: Decimator(every, rate_hz) for cid in per_step}
    pending = {cid: (np.zeros(0, np.int64), []) for cid in per_step}
    counts = {t: 0 for t in topic.values()}
    sent = {t: 0 for t in topic.values()}

    def columns_of(cid, datas):
        if cid not in fields:
            fields[cid] = [f.name for f in decoders[cid](datas[0]).DESCRIPTOR.fields]
        names = fields[cid]
        cols = _fast_doubles(datas, len(names))
        if cols is None:
            msgs = [decoders[cid](d) for d in datas]
            cols = np.array([[getattr(m, n) for n in names] for m in msgs], dtype=float).reshape(len(msgs), -1)
        return {n: cols[:, j] for j, n in enumerate(names)}

    # instances whose every step the scene wants (scene.full_rate(rec, instance, times, columns), not thinned)
    full_rate = {inst: True for inst in getattr(scene, "full_rate_instances", ())}
    outbuf = {cid: ([], []) for cid in per_step}    # kept rows waiting to be sent (bounded by flush_rows)

    def send_aligned(upto_ns, last):
        for cid in per_step:
            t, datas = pending[cid]
            n = int(np.searchsorted(t, upto_ns, side="right")) if upto_ns is not None else len(t)
            take_t, take_d = t[:n], datas[:n]
            pending[cid] = (t[n:], datas[n:])
            if not len(take_t):
                continue
            if full_rate.get(topic[cid][len("/fmu/"):]) and topic[cid].startswith("/fmu/"):
                scene.full_rate(rec, topic[cid][len("/fmu/"):], take_t, columns_of(cid, take_d))
            keep = dec[cid].keep(take_t)
            if last:
                keep[-1] = True
            idx = np.flatnonzero(keep)
            outbuf[cid][0].append(take_t[idx])
            outbuf[cid][1].extend(take_d[i] for i in idx)
        if last or max(len(outbuf[cid][1]) for cid in per_step) >= flush_rows:
            emit(last)

    def emit(last):
        batch = Batch({}, last)
        for cid in per_step:
            times, datas_k = outbuf[cid]
            outbuf[cid] = ([], [])
            if not datas_k:
                continue
            tk = np.concatenate(times)
            tc = time_column(tk)
            sent[topic[cid]] += len(tk)
            if topic[cid].startswith("/fmu/"):
                inst = topic[cid][len("/fmu/"):]
                root = entity_root.get(inst, f"/fmu/{inst}")
                cols = columns_of(cid, datas_k)
                for name, values in cols.items() if root is not None else ():   # None: only the scene gets it
                    rec.send_columns(f"{root}/{name}", indexes=[tc], columns=rr.Scalars.columns(scalars=values))
                batch.fmu[inst] = (tk, cols)
            elif schema_name[cid] == "foxglove.FrameTransform":
                msgs = [decoders[cid](d) for d in datas_k]
                q = np.array([[m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w] for m in msgs])
                tr = np.array([[m.translation.x, m.translation.y, m.translation.z] for m in msgs])
                child = msgs[0].child_frame_id or "frame"
                parent = msgs[0].parent_frame_id or "world"
                rec.send_columns(f"/{parent}/{child}", indexes=[tc],
                                 columns=rr.Transform3D.columns(translation=tr, quaternion=q))
        if scene is not None and batch.fmu:
            scene.batch(rec, batch)
        out.flush()   # hand the batch to the file now (the SDK's buffers stay bounded); raises a write error

    def other(cid, times, datas):
        name = schema_name[cid]
        dec_ = decoders[cid]
        if dec_ is None:
            return
        msgs = [dec_(d) for d in datas]
        if name in ("foxglove.Log", "hltst.Parameters"):
            sent[topic[cid]] += len(msgs)
        if name == "foxglove.Log":
            rec.send_columns(topic[cid], indexes=[time_column(times)], columns=rr.TextLog.columns(
                text=[m.message for m in msgs], level=[LOG_LEVELS.get(int(m.level), "INFO") for m in msgs]))
        elif name == "hltst.Parameters":
            for t, m in zip(times, msgs):
                rec.set_time("sim_time", duration=np.timedelta64(int(t), "ns"))
                text = "\n".join(f"{k} = {v!r}" for k, v in zip(m.names, m.values))
                rec.log(f"{topic[cid]}/{m.instance}", rr.TextDocument(text))
        elif scene is not None and hasattr(scene, "message"):
            scene.message(rec, topic[cid], times, msgs)

    for batch in iter_chunk_batches(path, summary):
        for cid, (times, datas) in batch.items():
            counts[topic[cid]] += len(times)
            if cid in pending:
                t0, d0 = pending[cid]
                pending[cid] = (np.concatenate([t0, times]), d0 + datas)
            else:
                other(cid, times, datas)
        ends = [pending[cid][0][-1] for cid in per_step if len(pending[cid][0])]
        if ends:
            send_aligned(int(min(ends)) - 1, False)   # rows strictly before the common horizon
    send_aligned(None, True)
    return {"messages": counts, "rows_sent": sent}
