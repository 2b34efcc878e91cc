"""The MCAP logger: an observer of the co-simulation master that records every signal of every step.

Layout of a log (docs/logs.md):
- metadata ``run``, ``parameters``, ``artifacts`` (name → SHA-256) and attachments (FMUs, SSP, scenario,
  .proto files), all before the first message; metadata ``run_end`` (status, steps) when the log is closed;
- ``/fmu/<instance>``: one protobuf message per instance and step with every Real input, output and local;
- ``/params``: the parameters of every instance at the start of each session;
- ``/tf``: ``foxglove.FrameTransform`` messages from the transform callbacks the caller supplies;
- ``/events``: ``foxglove.Log`` run events;
- ``/moves``: ``hltst.Move`` records (``kind`` "session_start", "move", "session_end") the runner passes to
  ``on_move``: one per settled pose and one per session start and end;
- attachment ``report.json`` (the run's report, added by ``attach_report`` after the analysis) and metadata
  ``run_end`` with its SHA-256.
Time base: log_time = publish_time = simulation time in ns; sequence = the step the message belongs to (over
the whole run): for /fmu/* and /tf the step written, for /events, /moves and /params the last step written
before them (the state they describe). No wall clock inside the file: the same run gives the same bytes.
zstd chunks (level 3) of ~1 MiB, chunk and message indexes, summary, chunk and data CRCs. The file is written
unbuffered, so a killed process leaves every finished chunk on disk; ``end_simulation`` writes the open chunk
and fsyncs after the last step. The logger knows MCAP and the master's observer interface, nothing of the table.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from google.protobuf import descriptor_pb2
from mcap.writer import CompressionType, IndexType

from .fastwriter import FastWriter, StepBlock
from .safetext import text
from .proto import (FrameTransformEncoder, double_message_layout, file_descriptor, file_descriptor_set, message_class,
                    proto_text)

#: uncompressed bytes of records a chunk holds before it is closed: 1 MiB (~0.8 s at 1 kHz); smaller chunks slow
#: ``read_log`` (256 KiB: ~1.5×), larger ones Foxglove's seeks (4 MiB: ~1.6×) and gain nothing at level 3 below
#: 4 MiB (``bench/layout_bench.py``)
CHUNK_SIZE = 1024 * 1024
#: every index mcap writes: chunk, message (one MessageIndex record per channel after each chunk: Foxglove's
#: TypeScript reader needs them), attachment and metadata indexes (docs/logs.md, "On-disk layout")
INDEX_TYPES = IndexType.CHUNK | IndexType.MESSAGE | IndexType.ATTACHMENT | IndexType.METADATA
#: steps queued at most before they are encoded together; a batch also ends at the step that fills the open chunk
#: (``_next_batch_end``), so batching does not hold back a chunk that would be complete on disk (a kill loses the
#: open chunk, as without batching)
BATCH_STEPS = 512
#: zstd level of the chunks (mcap's own default): of the layouts ``bench/layout_bench.py`` measures, the smallest log
#: that Foxglove's reader, mcap's Python reader and ours still read at full speed with at most 2 µs more logger CPU
#: per step: 1 MiB chunks at level 3 are 4.4 % smaller than at level 1 (334 vs 349 kB per simulated second, message
#: indexes included) for ~0.9 µs per step (docs/speed.md, "The size of an hour")
ZSTD_LEVEL = 3
#: chunk compression (``CompressionType``); read when a logger opens its file, like the constants above
COMPRESSION = CompressionType.ZSTD
LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


@dataclass
class TransformSpec:
    """A /tf transform computed from the master's values, for a batch of steps at once:
    fn(rows, master) -> (translations [m], rotations); ``rows`` is (k, n) (row i = ``master.values`` of the
    i-th step of the batch), translations (k, 3) or one (x, y, z), rotations (k, 4) as (qx, qy, qz, qw)."""

    parent: str
    child: str
    fn: Callable


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


#: /moves: field name → (number, protobuf type, repeated). Times in ns on the log's time line, angles in rad.
MOVE_FIELDS = [
    ("kind", 1, "string", False),               # "session_start", "move", "session_end"
    ("session", 2, "uint32", False),            # 0-based index of the session in the run
    ("experiment", 3, "string", False),         # identification / uniform_design / return_to_level / trajectory
    ("row", 4, "int32", False),                 # identification row (0-based in its session) / design run (1-based)
    ("layer", 5, "string", False),              # identification rows: "pitch" or "roll"
    ("controller", 6, "string", False),         # controller mode
    ("controller_parameter_names", 7, "string", True),
    ("controller_parameter_values", 8, "double", True),   # full precision
    ("payload_kg", 9, "double", False),
    ("target_pitch_rad", 10, "double", False),
    ("target_roll_rad", 11, "double", False),
    ("move_start_ns", 12, "int64", False),       # time of the step before the move's first step
    ("window_start_ns", 13, "int64", False),     # first step of the reading window
    ("window_end_ns", 14, "int64", False),       # last step of the reading window (= the settle step)
    ("pitch_measured_rad", 15, "double", False),  # mean over the reading window
    ("roll_measured_rad", 16, "double", False),
    ("pitch_rad", 17, "double", False),           # true pose at the settle step
    ("roll_rad", 18, "double", False),
    ("stroke_pitch_mm", 19, "double", False),     # measured strokes at the settle step (mean of the pair)
    ("stroke_roll_mm", 20, "double", False),
    ("settle_time_s", 21, "double", False),       # settle step − move start
    ("settled", 22, "bool", False),
    ("status", 23, "string", False),              # session_end: "ok" / "error"
]

MOVES_PROTO = """syntax = "proto3";

package hltst;

// One record of /moves: kind = "session_start" | "move" | "session_end". Times in ns on the log's time line.
message Move {
""" + "".join(f"  {'repeated ' if rep else ''}{typ} {name} = {num};\n" for name, num, typ, rep in MOVE_FIELDS) + "}\n"


def _moves_descriptor() -> descriptor_pb2.FileDescriptorProto:
    F = descriptor_pb2.FieldDescriptorProto
    types = {"string": F.TYPE_STRING, "double": F.TYPE_DOUBLE, "int64": F.TYPE_INT64, "int32": F.TYPE_INT32,
             "uint32": F.TYPE_UINT32, "bool": F.TYPE_BOOL}
    fd = descriptor_pb2.FileDescriptorProto(name="hltst/Move.proto", package="hltst", syntax="proto3")
    m = fd.message_type.add(name="Move")
    for name, num, typ, rep in MOVE_FIELDS:
        m.field.add(name=name, number=num, type=types[typ], label=F.LABEL_REPEATED if rep else F.LABEL_OPTIONAL)
    return fd


def _params_descriptor() -> descriptor_pb2.FileDescriptorProto:
    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="hltst/Parameters.proto", package="hltst", syntax="proto3")
    m = fd.message_type.add(name="Parameters")
    m.field.add(name="instance", number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    m.field.add(name="names", number=2, type=F.TYPE_STRING, label=F.LABEL_REPEATED)
    m.field.add(name="values", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    return fd


PARAMS_PROTO = """syntax = "proto3";

package hltst;

// Parameters of one FMU instance (names[i] = values[i]; Integers as doubles).
message Parameters {
  string instance = 1;
  repeated string names = 2;
  repeated double values = 3;
}
"""


class McapLogger:
    """Observer that writes one MCAP file for a whole run (one or more master sessions on one time line)."""

    def __init__(self, path: Path, run_meta: dict, parameters: dict, artifacts: dict[str, tuple[bytes, str]],
                 transforms: list[TransformSpec] = (), descriptions: dict | None = None):
        """``artifacts``: name → (bytes, media type), attached and hashed; ``run_meta``/``parameters``: str→str
        metadata; ``descriptions``: model → {variable: description} for the .proto comments."""
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.Log_pb2 import Log
        from mcap_protobuf.schema import build_file_descriptor_set

        self.path = Path(path)
        self._fh = Unbuffered(open(self.path, "wb", buffering=0))
        self.writer = FastWriter(self._fh, chunk_size=CHUNK_SIZE, compression=COMPRESSION,
                             zstd_level=ZSTD_LEVEL, index_types=INDEX_TYPES, use_chunking=True, use_statistics=True,
                             use_summary_offsets=True, enable_crcs=True, enable_data_crcs=True)
        self.writer.start(profile="", library="hltst-twin")
        self.run_meta = {text(k): text(v) for k, v in run_meta.items()}   # paths: UTF-8 whatever the locale
        self.parameters = {text(k): text(v) for k, v in parameters.items()}
        self.artifacts = dict(artifacts)
        self.transforms = list(transforms)
        self.descriptions = descriptions or {}
        self._FrameTransform, self._Log = FrameTransform, Log
        self._fds = build_file_descriptor_set
        self._params_cls = message_class(_params_descriptor(), "Parameters")
        self._move_cls = message_class(_moves_descriptor(), "Move")
        self._t0 = time.monotonic()
        self.report_sha256 = None
        self._started = False
        self._closed = False
        self.step_count = 0          # steps written over the whole run
        self._step_base = 0          # steps of the sessions before the current one
        self._channels = {}
        self.message_count = 0

    # -- observer interface -------------------------------------------------------------------------
    def on_start(self, master) -> None:
        """A session starts. The first one writes the header records and its initial state as step 0; a later
        one continues the sequence (its initial state is the previous session's last written step)."""
        first = not self._started
        if first:
            self._write_header_records(master)
            self._started = True
        t_ns = self._t_ns(master)
        for name in master.order:
            names, values = [], []
            for pname, v in sorted(master.parameters[name].items()):
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    names.append(pname)
                    values.append(float(v))
            msg = self._params_cls(instance=name, names=names, values=values)
            self._add(self._params_ch, t_ns, msg.SerializeToString(), max(self.step_count - 1, 0))
        if first:
            self._write_step(master, t_ns, 0)
            self.step_count = 1
        self._step_base = self.step_count - 1 - master.step_index

    def on_step(self, master) -> None:
        seq = self._step_base + master.step_index
        self._write_step(master, self._t_ns(master), seq)
        self.step_count = seq + 1

    def on_event(self, master, level: str, message: str, source: str = "master") -> None:
        if not self._started:
            return
        t_ns = self._t_ns(master)
        log = self._Log(level=LEVELS.get(level, 2), message=message, name=source)
        log.timestamp.FromNanoseconds(t_ns)
        self._add(self._events_ch, t_ns, log.SerializeToString(), max(self.step_count - 1, 0))

    def on_move(self, master, record: dict) -> None:
        """A /moves record (fields of ``MOVE_FIELDS``) at the current step."""
        if not self._started:
            return
        t_ns = self._t_ns(master)
        self._add(self._moves_ch, t_ns, self._move_cls(**record).SerializeToString(), max(self.step_count - 1, 0))

    def on_end(self, master, status: str) -> None:
        self.on_event(master, "info" if status == "ok" else "error", f"session end: {status}")

    # -- writing --------------------------------------------------------------------------------------
    def _t_ns(self, master) -> int:
        return int(round((master.time_offset_s + master.time_s) * 1e9))

    def _add(self, channel: int, t_ns: int, data: bytes, seq: int) -> None:
        self.writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        self.message_count += 1

    def _write_step(self, master, t_ns: int, seq: int) -> None:
        """Queue the step: ``master.values`` copied into the batch (one memoryview copy); at the batch's end
        (``_next_batch_end``), and before any other record is written, ``_flush_steps`` encodes the batch."""
        if master is not self._rows_master:
            self._flush_steps()
            if master.values.size != self._rows.shape[1]:
                raise ValueError(f"a session with {master.values.size} recorded values in a log of "
                                 f"{self._rows.shape[1]}")
            self._rows_master = master
            self._values_mv = memoryview(master.values).cast("B")
        k = self._pending
        nb = self._row_bytes
        self._rows_mv[k * nb:(k + 1) * nb] = self._values_mv
        self._times.append(t_ns)
        self._seqs.append(seq)
        self._pending = k + 1
        self.message_count += self._step_messages
        if k + 1 >= self._batch_end:
            self._flush_steps()

    def _flush_steps(self) -> None:
        """Write the queued steps: every instance's message and the /tf ones laid out in one row per step by
        ``StepBlock.fill_rows`` (the transforms evaluated on the whole batch, encoded in runs of equal layout), each
        run written at once; the same records as step by step."""
        k = self._pending
        if not k:
            return
        self._pending = 0
        rows = self._rows[:k]
        times, seqs = self._times, self._seqs
        self._times, self._seqs = [], []
        per_tf = []
        for spec, enc in self._tf_pairs:
            translation, rotation = spec.fn(rows, self._rows_master)
            per_tf.append(enc.encode_runs(times, np.broadcast_to(np.asarray(translation, dtype=float), (k, 3)),
                                          np.broadcast_to(np.asarray(rotation, dtype=float), (k, 4))))
        # the steps where any transform's layout changes split the batch
        cuts = sorted({a for runs in per_tf for a, _, _ in runs} | {0, k})
        for a, b in zip(cuts[:-1], cuts[1:]):
            tails = []
            for ch, runs in zip(self._tf_channels, per_tf):
                start, _, data = next(run for run in runs if run[0] <= a < run[1])
                tails.append((ch, data[a - start:b - start]))
            filled = self._step_block.fill_rows(rows[a:b], times[a:b], seqs[a:b], tails)
            self.writer.add_rows(self._step_block, filled, times[a:b], seqs[a:b], self._tf_channels)
        self._step_bytes = filled.shape[1]
        self._batch_end = self._next_batch_end()

    def _next_batch_end(self) -> int:
        """Steps in the next batch: ``BATCH_STEPS``, or fewer when the open chunk fills before: the step after
        which it holds more than its limit ends the batch (estimated from the last step's size; the /tf message
        varies by a byte or two, so the chunk is written at most a few steps later than step by step)."""
        room = self.writer.chunk_room()
        return max(1, min(BATCH_STEPS, room // self._step_bytes + 1)) if self._step_bytes else BATCH_STEPS

    def _write_header_records(self, master) -> None:
        w = self.writer
        protos = {"hltst/Parameters.proto": PARAMS_PROTO.encode(), "hltst/Move.proto": MOVES_PROTO.encode()}
        schema_of_model = {}
        for name in master.order:
            inst = master.instances[name]
            model = inst.model_description.modelName
            fields = master.layout[name][1]
            if model not in schema_of_model:
                fd = file_descriptor(model, fields)
                schema_of_model[model] = w.register_schema(f"hltst.fmu.{model}", "protobuf", file_descriptor_set(fd))
                comments = {v.name: f"[{inst.units.get(v.name) or '-'}] {v.causality}: {v.description or ''}"
                            for v in inst.model_description.modelVariables}
                protos[f"hltst/fmu/{model}.proto"] = proto_text(model, fields, comments=comments).encode()
            self._channels[name] = w.register_channel(f"/fmu/{name}", "protobuf", schema_of_model[model],
                                                      {"instance": name, "model": model})
        params_schema = w.register_schema("hltst.Parameters", "protobuf", file_descriptor_set(_params_descriptor()))
        self._params_ch = w.register_channel("/params", "protobuf", params_schema)
        tf_schema = w.register_schema("foxglove.FrameTransform", "protobuf",
                                      self._fds(self._FrameTransform).SerializeToString())
        self._tf_encoders = [FrameTransformEncoder(s.parent, s.child) for s in self.transforms]
        self._tf_channels = [w.register_channel("/tf", "protobuf", tf_schema, {"parent": s.parent, "child": s.child})
                             for s in self.transforms]
        # master.values holds the instances' recorded variables back to back in layout order
        layout = list(master.layout.items())
        assert all(off == sum(len(n) for _, (_, n) in layout[:i]) for i, (_, (off, _)) in enumerate(layout))
        self._step_block = StepBlock([self._channels[name] for name, _ in layout],
                                     [double_message_layout(len(names)) for _, (_, names) in layout])
        self._tf_pairs = list(zip(self.transforms, self._tf_encoders))
        self._step_messages = len(layout) + len(self._tf_channels)
        self._rows = np.zeros((BATCH_STEPS, master.n_recorded))
        self._rows_mv = memoryview(self._rows).cast("B")
        self._row_bytes = 8 * master.n_recorded
        self._rows_master, self._pending, self._times, self._seqs = None, 0, [], []
        self._step_bytes, self._batch_end = 0, BATCH_STEPS
        w.before_write = self._flush_steps
        log_schema = w.register_schema("foxglove.Log", "protobuf", self._fds(self._Log).SerializeToString())
        self._events_ch = w.register_channel("/events", "protobuf", log_schema)
        moves_schema = w.register_schema("hltst.Move", "protobuf", file_descriptor_set(_moves_descriptor()))
        self._moves_ch = w.register_channel("/moves", "protobuf", moves_schema)
        for pname, data in protos.items():
            self.artifacts[f"proto/{pname}"] = (data, "text/x-protobuf")
        hashes = {name: sha256_bytes(data) for name, (data, _) in sorted(self.artifacts.items())}
        self.artifact_hashes = hashes
        w.add_metadata("run", {**self.run_meta, "step_size_s": repr(master.step_s)})
        w.add_metadata("parameters", self.parameters)
        w.add_metadata("artifacts", hashes)
        for name, (data, media) in sorted(self.artifacts.items()):
            w.add_attachment(create_time=0, log_time=0, name=name, media_type=media, data=data)

    def end_simulation(self) -> None:
        """The last step is written: write the open chunk and make the file durable (fsync), so a process killed
        during the analysis that follows loses no message."""
        if self._closed or not self._started:
            return
        self._flush_steps()
        self.writer._Writer__finalize_chunk()
        self._fh.sync()

    def attach_report(self, data: bytes, name: str = "report.json") -> None:
        """Attach the run's report (after ``end_simulation``); its SHA-256 goes into ``run_end`` and the
        manifest."""
        if self._closed or not self._started:
            return
        self.end_simulation()
        self.writer.add_attachment(create_time=0, log_time=0, name=name, media_type="application/json", data=data)
        self.report_sha256 = sha256_bytes(data)

    def close(self, status: str = "ok") -> None:
        """Finish the file (summary, indexes) and write ``<stem>.manifest.json`` next to it."""
        if self._closed:
            return
        self._closed = True
        if self._started:
            end = {"status": status, "steps": str(self.step_count), "messages": str(self.message_count)}
            if self.report_sha256:
                end["report_sha256"] = self.report_sha256
            self.writer.add_metadata("run_end", end)
        self.writer.finish()
        self._fh.close()
        manifest = {
            "log": self.path.name,
            "sha256": sha256_file(self.path),
            "bytes": self.path.stat().st_size,
            "artifacts": getattr(self, "artifact_hashes", {}),
            "status": status,
            "steps": self.step_count,
            "report_sha256": self.report_sha256,
            "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "wall_clock_s": round(time.monotonic() - self._t0, 3),
        }
        from .atomic import write_atomic

        write_atomic(manifest_path(self.path), json.dumps(manifest, indent=2))


class Unbuffered:
    """Hands every write straight to the OS (mcap would wrap a raw file in a BufferedWriter it never flushes
    before ``finish``), so a killed process leaves every finished chunk on disk."""

    def __init__(self, raw):
        self._raw = raw

    def write(self, data) -> int:
        # the views are released explicitly, not when their frame dies: ``data`` can be a view of the writer's
        # reused buffer, which refuses the next write while any view of it is alive, and a profiler that samples
        # frames (Dask's does) can keep this frame's locals alive after it returns
        with memoryview(data) as view:
            total, done = view.nbytes, 0
            try:
                while done < total:
                    with view[done:] as rest:
                        done += self._raw.write(rest)
            except OSError as exc:  # full disk, …: name the file (what is on disk so far stays recoverable)
                if exc.filename is None:
                    exc.filename = getattr(self._raw, "name", None)
                raise
        return total

    def tell(self) -> int:
        return self._raw.tell()

    def sync(self) -> None:
        import os

        os.fsync(self._raw.fileno())

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._raw.close()


def manifest_path(log_path: Path) -> Path:
    log_path = Path(log_path)
    return log_path.with_name(log_path.stem + ".manifest.json")
