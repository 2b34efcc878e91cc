"""MCAP log → Rerun recording, streamed in bounded memory with ``rr.send_columns`` (one call per entity and
batch, never ``rr.log`` per sample).

``write_recording`` streams (``reader.read_log`` decodes a whole log at once instead): it reads the log chunk by chunk (``fastreader.iter_chunk_batches``), keeps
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

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from ..fastreader import check_data, iter_chunk_batches
from ..reader import check_encodings, fast_doubles
from .rrd_file import RrdFile

LOG_LEVELS = {0: "TRACE", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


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


def metadata_markdown(metadata: dict) -> str:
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
    rec.log("/run", rr.TextDocument(metadata_markdown(metadata), media_type=rr.MediaType.MARKDOWN), static=True)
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
        cols = fast_doubles(datas, len(names))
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
