"""MCAP log → Rerun recording, with ``rr.send_columns`` only (one call per entity and component, never
``rr.log`` per sample).

``read_log`` decodes a log into columns: per channel the log times and, for protobuf messages, one numpy array
per scalar field (using the schema stored in the file, so any self-describing protobuf log reads).
``write_recording`` sends those columns on the ``sim_time`` timeline: every /fmu/<instance> field as a scalar
series under the entity root the caller maps the instance to, /tf as Transform3D, /events as TextLog; the
caller adds its own scene (``scene(rec, log)``) and blueprint. Knows MCAP and Rerun, nothing of the table.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .fastreader import iter_chunk_messages

LOG_LEVELS = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


@dataclass
class ChannelData:
    topic: str
    schema: str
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


def read_log(path: Path) -> LogData:
    """Decode every message of a log (it must be readable: run ``twin verify --recover`` on a damaged one).

    /fmu/* channels whose messages are all doubles with one-byte keys and every field present (what our logger
    writes) are decoded in one numpy pass; anything else goes through the protobuf classes built from the
    file's own schemas."""
    channels: dict[int, ChannelData] = {}
    raw: dict[int, list] = {}
    schemas = {}
    factory = DecoderFactory()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
        fast = iter_chunk_messages(path, summary)
        if fast is not None:
            for cid, channel in summary.channels.items():
                channels[cid] = ChannelData(channel.topic, summary.schemas[channel.schema_id].name
                                            if channel.schema_id in summary.schemas else "")
                raw[cid] = []
                schemas[cid] = summary.schemas.get(channel.schema_id)
            for cid, log_time, data in fast:
                channels[cid].times_ns.append(log_time)
                raw[cid].append(data)
        else:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                ch = channels.get(channel.id)
                if ch is None:
                    ch = channels[channel.id] = ChannelData(channel.topic, schema.name if schema else "")
                    raw[channel.id] = []
                    schemas[channel.id] = schema
                ch.times_ns.append(message.log_time)
                raw[channel.id].append(message.data)
    for cid, ch in channels.items():
        schema = schemas[cid]
        decoder = factory.decoder_for("protobuf", schema) if schema is not None else None
        if decoder is None:
            continue
        if ch.topic.startswith("/fmu/") and raw[cid]:
            names = [f.name for f in decoder(raw[cid][0]).DESCRIPTOR.fields]
            cols = _fast_doubles(raw[cid], len(names))
            if cols is None:
                msgs = [decoder(d) for d in raw[cid]]
                cols = np.array([[getattr(m, n) for n in names] for m in msgs], dtype=float).reshape(len(msgs), -1)
            ch.columns = {n: np.ascontiguousarray(cols[:, j]) for j, n in enumerate(names)}
        else:
            ch.messages = [decoder(d) for d in raw[cid]]
    return LogData(channels, metadata)


def _fast_doubles(datas: list, n_fields: int):
    """All messages as an (m, n) array when each is exactly fields 1..n (≤ 15) as doubles in order, else None."""
    if not 1 <= n_fields <= 15 or any(len(d) != 9 * n_fields for d in datas):
        return None
    rec = np.frombuffer(b"".join(datas), dtype=np.dtype([("k", "u1"), ("v", "<f8")])).reshape(len(datas), n_fields)
    keys = np.array([(i << 3) | 1 for i in range(1, n_fields + 1)], dtype=np.uint8)
    if not np.array_equal(rec["k"], np.broadcast_to(keys, rec["k"].shape)):
        return None
    return rec["v"].astype(float)


def write_recording(log: LogData, out_rrd: Path, entity_root: dict, application_id: str = "hltst-twin",
                    scene=None, blueprint=None, recording_id: str | None = None) -> Path:
    """Write ``out_rrd``; ``entity_root`` maps an FMU instance to its entity path (default /fmu/<instance>)."""
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.save(str(out_rrd), default_blueprint=blueprint)
    for ch in log.channels.values():
        if not ch.times_ns:
            continue
        t = rr.TimeColumn("sim_time", duration=ch.times_s)
        if ch.topic.startswith("/fmu/"):
            inst = ch.topic[len("/fmu/"):]
            root = entity_root.get(inst, f"/fmu/{inst}")
            for name, values in ch.columns.items():
                rec.send_columns(f"{root}/{name}", indexes=[t], columns=rr.Scalars.columns(scalars=values))
        elif ch.schema == "foxglove.FrameTransform":
            q = np.array([[m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w] for m in ch.messages])
            tr = np.array([[m.translation.x, m.translation.y, m.translation.z] for m in ch.messages])
            child = ch.messages[0].child_frame_id or "frame"
            parent = ch.messages[0].parent_frame_id or "world"
            rec.send_columns(f"/{parent}/{child}", indexes=[t],
                             columns=rr.Transform3D.columns(translation=tr, quaternion=q))
        elif ch.schema == "foxglove.Log":
            rec.send_columns("/events", indexes=[t], columns=rr.TextLog.columns(
                text=[m.message for m in ch.messages], level=[LOG_LEVELS.get(int(m.level), "INFO") for m in ch.messages]))
    if scene is not None:
        scene(rec, log)
    rec.flush()
    rec.disconnect()
    return Path(out_rrd)
