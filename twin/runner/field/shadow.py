"""`twin shadow`: the twin beside a recorded time series of a real table.

A record holds, at a constant sample rate ≥ 10 Hz, the four actual cylinder lengths, the payload and the
inclinometer reading (``RECORD_COLUMNS``), as CSV or as MCAP (topic ``/record``, protobuf ``hltst.TableRecord``,
``RECORD_PROTO``). The recorded strokes and payload drive the SwingTable FMU through our master, one FMU step
per sample at the record's rate, with the identified table model as its parameters and a noise-free
inclinometer: its reading is the twin's prediction. Residuals (measured − predicted) per axis, their bias and
RMSE overall and per time block; settled poses, Δr4/Δr5 re-estimated over a sliding window of them, drift events
(``twin.core.tracking``). The prediction is logged beside the measurement to ``shadow.mcap``
(/fmu/table: the FMU's own signals; /fmu/shadow: measured, predicted and residual angles) and to ``shadow.rrd``
(Rerun: /shadow/<axis>/{measured,predicted,residual}_deg overlaid in one view per axis).
"""
from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...core.geometry import G_M_PER_S2, PAPER_TABLE, TableSpec
from ...core.identify import t95
from ...core.tracking import (MIN_SEGMENT_POSES, DriftTracker, estimate_after_change, fit_side_differences,
                             locate_change, pose_rows, poses_from_record)
from ...log.safetext import texts
from ..inputs.data import DataError
from .identified import TableModel

LENGTHS = ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm")
RECORD_COLUMNS = ("time_s", *LENGTHS, "payload_kg", "pitch_measured_deg", "roll_measured_deg")
RECORD_TOPIC = "/record"
RECORD_MESSAGE = "TableRecord"
RECORD_PACKAGE = "hltst"
RECORD_PROTO = """syntax = "proto3";

package hltst;

// One sample of a real table's record (twin shadow). log_time = publish_time = time_s in ns.
message TableRecord {
  double time_s = 1;              // [s] sample time, constant rate >= 10 Hz
  double len_pitch_side1_mm = 2;  // [mm] actual hinge-to-hinge length, pitch cylinder side 1
  double len_pitch_side2_mm = 3;  // [mm] pitch cylinder side 2
  double len_roll_side1_mm = 4;   // [mm] roll cylinder side 1
  double len_roll_side2_mm = 5;   // [mm] roll cylinder side 2
  double payload_kg = 6;          // [kg] payload on the table
  double pitch_measured_deg = 7;  // [deg] inclinometer, pitch
  double roll_measured_deg = 8;   // [deg] inclinometer, roll
}
"""
SHADOW_FIELDS = ("pitch_measured_deg", "pitch_predicted_deg", "pitch_residual_deg", "roll_measured_deg",
                 "roll_predicted_deg", "roll_residual_deg")
MIN_RATE_HZ = 10.0


@dataclass
class Record:
    """A record's samples; ``where[i]`` says where sample i came from ("FILE:LINE" or "FILE: message N")."""

    time_s: np.ndarray
    lengths_mm: np.ndarray       # (n, 4) in LENGTHS order
    payload_kg: np.ndarray
    pitch_measured_deg: np.ndarray
    roll_measured_deg: np.ndarray
    where: list = field(default_factory=list)
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.time_s)

    @property
    def step_s(self) -> float:
        return float((self.time_s[-1] - self.time_s[0]) / (self.n - 1))

    def column(self, name: str) -> np.ndarray:
        if name in LENGTHS:
            return self.lengths_mm[:, LENGTHS.index(name)]
        return getattr(self, name)

    def table(self) -> np.ndarray:
        return np.column_stack([self.column(c) for c in RECORD_COLUMNS])


# -- reading and checking ------------------------------------------------------------------------------------
def check_record(rec: Record, table: TableSpec = PAPER_TABLE) -> None:
    """DataError naming the sample for: NaN/inf, non-increasing time, a rate that is not constant or < 10 Hz,
    a stroke beyond the end stops of ``table``'s cylinders, a negative payload."""
    if rec.n < 2:
        raise DataError(f"{rec.source}: {rec.n} samples; a record needs at least 2")
    for name in RECORD_COLUMNS:
        v = rec.column(name)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise DataError(f"{rec.where[bad[0]]}: {name}: {float(v[bad[0]])!r} is not a finite number")
    dt = np.diff(rec.time_s)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = bad[0] + 1
        raise DataError(f"{rec.where[i]}: time_s: {float(rec.time_s[i])!r} s does not increase (previous sample "
                        f"{float(rec.time_s[i - 1])!r} s)")
    step = float(np.median(dt))
    bad = np.flatnonzero(np.abs(dt - step) > 1e-3 * step + 1e-9)
    if bad.size:
        i = bad[0] + 1
        raise DataError(f"{rec.where[i]}: time_s: interval {dt[bad[0]]:.6g} s differs from the record's "
                        f"{step:.6g} s; the record must have a constant sample rate (resample it first)")
    if step > 1.0 / MIN_RATE_HZ + 1e-9:
        raise DataError(f"{rec.source}: sample rate {1.0 / step:.4g} Hz is below {MIN_RATE_HZ:g} Hz")
    for j, name in enumerate(LENGTHS):
        g = table.layers["pitch" if "pitch" in name else "roll"]
        lo, hi = g.end_stop_min_mm, g.end_stop_max_mm
        v = rec.lengths_mm[:, j]
        bad = np.flatnonzero((v < lo) | (v > hi))
        if bad.size:
            raise DataError(f"{rec.where[bad[0]]}: {name}: {v[bad[0]]:.4f} mm is outside the mechanism (end stops "
                            f"[{lo:.1f}, {hi:.1f}] mm)")
    bad = np.flatnonzero(rec.payload_kg < 0)
    if bad.size:
        raise DataError(f"{rec.where[bad[0]]}: payload_kg: {float(rec.payload_kg[bad[0]])!r} is negative")


def record_from_rows(a: np.ndarray, where: list, source: str) -> Record:
    """A ``Record`` of the rows of ``a`` ((n, 8), columns in ``RECORD_COLUMNS`` order), not checked; ``where`` names
    each row for messages (``FILE:LINE``, a message number), ``source`` the file."""
    return Record(a[:, 0].copy(), a[:, 1:5].copy(), a[:, 5].copy(), a[:, 6].copy(), a[:, 7].copy(), where, source)


def read_record(path, table: TableSpec = PAPER_TABLE) -> Record:
    """A record from CSV (columns ``RECORD_COLUMNS``) or MCAP (topic /record); checked against ``table``
    (``check_record``)."""
    from ..inputs.scenario import LIMITS

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    max_bytes = LIMITS["shadow: record file"].hi
    size = path.stat().st_size
    if size > max_bytes:
        raise DataError(f"{path}: {size} bytes; a record may be at most {max_bytes} bytes ({max_bytes >> 20} MiB)")
    if path.suffix.lower() == ".mcap":
        rec = _read_record_mcap(path)
    else:
        from ..inputs.csvtable import read_csv_columns

        cols, lines = read_csv_columns(path, RECORD_COLUMNS, finite=False, max_bytes=max_bytes,
                                       max_rows=LIMITS["shadow: record samples"].hi, what="a record")
        rec = record_from_rows(np.column_stack([cols[c] for c in RECORD_COLUMNS]), [f"{path}:{n}" for n in lines],
                          str(path))
    check_record(rec, table)
    return rec


def _read_record_mcap(path: Path) -> Record:
    from ..logtools.logdata import load_log

    from ..inputs.scenario import LIMITS

    log = load_log(path, "the record", expect={RECORD_TOPIC: f"{RECORD_PACKAGE}.{RECORD_MESSAGE}"},
                   per_topic={RECORD_TOPIC: (LIMITS["shadow: record samples"].hi, "shadow: record samples")})
    chans = log.topic(RECORD_TOPIC)
    if not chans:
        if log.fmu("table") is not None:
            raise DataError(f"{path}: a twin run's log, not a record: export it first with "
                            f"twin shadow --export-record {path} OUT.csv")
        raise DataError(f"{path}: no {RECORD_TOPIC} topic (schema {RECORD_PACKAGE}.{RECORD_MESSAGE}, see README)")
    msgs = chans[0].messages
    if not msgs:
        raise DataError(f"{path}: {RECORD_TOPIC} holds no messages")
    names = {f.name for f in msgs[0].DESCRIPTOR.fields}
    missing = [c for c in RECORD_COLUMNS if c not in names]
    if missing:
        raise DataError(f"{path}: {RECORD_TOPIC}: message lacks field(s) {', '.join(missing)}")
    a = np.array([[getattr(m, c) for c in RECORD_COLUMNS] for m in msgs], dtype=float)
    return record_from_rows(a, [f"{path}: {RECORD_TOPIC} message {i + 1}" for i in range(len(msgs))], str(path))


def write_record(path: Path, rec: Record) -> Path:
    """Write a record as CSV or (suffix .mcap) MCAP, atomically."""
    from ...log.atomic import AtomicFile
    from ..outputs.outfiles import atomic_write_csv

    path = Path(path)
    if path.suffix.lower() != ".mcap":
        rows = [[repr(float(v)) for v in row] for row in rec.table()]
        return atomic_write_csv(path, list(RECORD_COLUMNS), rows)
    from mcap.writer import CompressionType, Writer

    from ...log.proto import RecordEncoder, file_descriptor, file_descriptor_set

    enc = RecordEncoder(len(RECORD_COLUMNS))
    with AtomicFile(path) as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="hltst-twin")
        sid = w.register_schema(f"{RECORD_PACKAGE}.{RECORD_MESSAGE}", "protobuf",
                                file_descriptor_set(file_descriptor(RECORD_MESSAGE, list(RECORD_COLUMNS),
                                                                    package=RECORD_PACKAGE)))
        cid = w.register_channel(RECORD_TOPIC, "protobuf", sid)
        for i, row in enumerate(rec.table()):
            t_ns = int(round(row[0] * 1e9))
            w.add_message(cid, log_time=t_ns, data=enc.encode(row), publish_time=t_ns, sequence=i)
        w.add_attachment(create_time=0, log_time=0, name="proto/hltst/TableRecord.proto",
                         media_type="text/x-protobuf", data=RECORD_PROTO.encode())
        w.finish()
    return path


def record_from_log(log_path: Path, rate_hz: float | None = None) -> Record:
    """A record from a twin run's MCAP log: actual cylinder lengths (/fmu/cyl_*.length_mm), the table's payload
    input and inclinometer reading (/fmu/table), at the log's rate or decimated to ``rate_hz``."""
    from ...fmu.ssp import CYLINDERS
    from ..logtools.logdata import TWIN_SCHEMAS, load_log

    log_path = Path(log_path)
    if not log_path.is_file():
        raise DataError(f"{log_path}: no such file")
    log = load_log(log_path, expect=TWIN_SCHEMAS)
    table = log.fmu("table")
    cyl = {c: log.fmu(c) for c in CYLINDERS}
    if table is None or any(v is None for v in cyl.values()):
        raise DataError(f"{log_path}: not a twin run's log (needs /fmu/table and /fmu/cyl_*)")
    t = table.times_s
    for c, ch in cyl.items():
        if len(ch.times_ns) != len(t):
            raise DataError(f"{log_path}: /fmu/{c} has {len(ch.times_ns)} messages, /fmu/table {len(t)}")
    try:
        a = np.column_stack([t, *(cyl[c].columns["length_mm"] for c in ("cyl_pitch_1", "cyl_pitch_2", "cyl_roll_1",
                                                                         "cyl_roll_2")),
                             table.columns["payload_kg"], np.degrees(table.columns["pitch_measured_rad"]),
                             np.degrees(table.columns["roll_measured_rad"])])
    except KeyError as exc:
        raise DataError(f"{log_path}: the log lacks the signal {exc} (not a hltst-twin run's log?)") from None
    if rate_hz is not None:
        step = float(np.median(np.diff(t)))
        k = round(1.0 / (rate_hz * step))
        if k < 1 or abs(k * step * rate_hz - 1.0) > 1e-6:
            raise DataError(f"--rate {rate_hz:g} Hz: the log's rate {1 / step:g} Hz is not an integer multiple")
        a = a[::k]
    return record_from_rows(a, [f"{log_path}: sample {i + 1}" for i in range(len(a))], str(log_path))


# -- the twin beside the record ------------------------------------------------------------------------------
@dataclass
class ShadowSettings:
    drift_mm: float = 0.02
    window: int = 8                 # settled poses per estimate
    settle_tol_mm: float = 0.02
    dwell_s: float = 0.2
    block_s: float = 5.0            # residual statistics per block of this length

    def check(self) -> None:
        if not (self.drift_mm > 0 and math.isfinite(self.drift_mm)):
            raise ValueError(f"--drift-mm must be > 0, got {self.drift_mm}")
        if self.window < 2:
            raise ValueError(f"--window must be >= 2 poses, got {self.window}")
        if not self.settle_tol_mm > 0 or not self.dwell_s > 0 or not self.block_s > 0:
            raise ValueError("--settle-tol-mm, --dwell-s and --block-s must be > 0")


class _ShadowChannel:
    """Master observer (after the MCAP logger): /fmu/shadow, one message per step with the measured, predicted
    and residual angles [deg]."""

    def __init__(self, logger, rec: Record, predicted: dict):
        self.logger, self.rec, self.pred = logger, rec, predicted

    def on_start(self, master):
        from ...log.proto import RecordEncoder, file_descriptor, file_descriptor_set

        w = self.logger.writer
        sid = w.register_schema("hltst.fmu.Shadow", "protobuf",
                                file_descriptor_set(file_descriptor("Shadow", list(SHADOW_FIELDS))))
        self.cid = w.register_channel("/fmu/shadow", "protobuf", sid, {"instance": "shadow", "model": "Shadow"})
        self.enc = RecordEncoder(len(SHADOW_FIELDS))
        self._write(master)

    def on_step(self, master):
        self._write(master)

    def _write(self, master):
        k = master.step_index
        t_ns = int(round((master.time_offset_s + master.time_s) * 1e9))
        self.logger.writer.add_message(self.cid, log_time=t_ns, publish_time=t_ns, sequence=k,
                                       data=self.enc.encode(shadow_values(self.rec, self.pred, master)))


def shadow_values(rec: Record, pred: dict, master) -> list:
    """The /fmu/shadow values of the master's current step (``SHADOW_FIELDS`` order) [deg]."""
    k = master.step_index
    p = math.degrees(master.values[pred["pitch"]])
    r = math.degrees(master.values[pred["roll"]])
    mp, mr = float(rec.pitch_measured_deg[k]), float(rec.roll_measured_deg[k])
    return [mp, p, mp - p, mr, r, mr - r]

    def on_end(self, master, status):
        pass


def predict(rec: Record, model: TableModel, fmu_path: Path, mcap_path: Path | None = None,
            meta: dict | None = None, live=None) -> tuple[np.ndarray, np.ndarray]:
    """Drive the SwingTable FMU with the record (one step per sample at the record's rate); returns its
    inclinometer output [rad] per sample (noise-free: the twin's prediction). Logs to ``mcap_path`` if given;
    ``live(rec, predicted indices)`` gives an observer streaming the shadow recording while it runs."""
    from ...cosim.master import Master
    from ...cosim.ssp import Component, SystemDescription
    from ...fmu.ssp import parameter_bindings

    step = rec.step_s
    params = parameter_bindings(model.plant_params(), table=model.table)["table"]
    params.update({name: float(rec.lengths_mm[0, j]) for j, name in enumerate(LENGTHS)})
    params["payload_kg"] = float(rec.payload_kg[0])
    system = SystemDescription("shadow", {"table": Component("table", Path(fmu_path), {})}, [], step)
    master = Master(system, step_s=step, order=["table"], parameters={"table": params})
    master.time_offset_s = float(rec.time_s[0])
    ip, ir = master.index("table", "pitch_measured_rad"), master.index("table", "roll_measured_rad")
    logger = None
    if mcap_path is not None:
        from ...log.mcap_log import McapLogger

        artifacts = {"SwingTable.fmu": (Path(fmu_path).read_bytes(), "application/zip"),
                     "proto/hltst/TableRecord.proto": (RECORD_PROTO.encode(), "text/x-protobuf")}
        logger = McapLogger(mcap_path, {"kind": "shadow", **(meta or {})},
                            {f"model.{k}": v for k, v in model.as_dict().items()}, artifacts)
        master.observers = [logger, _ShadowChannel(logger, rec, {"pitch": ip, "roll": ir})]
    live_obs = live(rec, {"pitch": ip, "roll": ir}) if live is not None else None
    if live_obs is not None:
        master.observers.append(live_obs)
    pitch = np.empty(rec.n)
    roll = np.empty(rec.n)
    status = "error"
    try:
        master.initialize()
        pitch[0], roll[0] = master.values[ip], master.values[ir]
        names = [(name, j) for j, name in enumerate(LENGTHS)]
        L, M = rec.lengths_mm, rec.payload_kg
        for k in range(1, rec.n):
            for name, j in names:
                master.set_input("table", name, float(L[k, j]))
            master.set_input("table", "payload_kg", float(M[k]))
            master.step()
            pitch[k], roll[k] = master.values[ip], master.values[ir]
        status = "ok"
    finally:
        master.terminate(status)
        if logger is not None:
            logger.close(status)
        if live_obs is not None:
            live_obs.close(status)
    return pitch, roll


def residual_stats(res_deg: np.ndarray) -> dict:
    return {"n": int(res_deg.size), "bias_deg": float(np.mean(res_deg)), "rmse_deg": float(np.sqrt(np.mean(res_deg**2))),
            "std_deg": float(np.std(res_deg)), "max_abs_deg": float(np.max(np.abs(res_deg)))}


def analyse(rec: Record, model: TableModel, pitch_pred_rad: np.ndarray, roll_pred_rad: np.ndarray,
            settings: ShadowSettings, reference_given: bool) -> dict:
    """Residuals, settled poses, window estimates and drift events (the JSON of ``twin shadow --json``)."""
    res = {"pitch": rec.pitch_measured_deg - np.degrees(pitch_pred_rad),
           "roll": rec.roll_measured_deg - np.degrees(roll_pred_rad)}
    t = rec.time_s
    # a live stream's missing samples (``twin.runner.opcua``) are NaN measurements on the record's time grid:
    # statistics leave them out and no settled pose spans them; a record read from a file has none
    measured = np.isfinite(rec.pitch_measured_deg) & np.isfinite(rec.roll_measured_deg)
    complete = bool(measured.all())
    blocks = []
    edges = np.arange(t[0], t[-1] + settings.block_s, settings.block_s)
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (t >= a) & (t < b) if b < t[-1] else (t >= a)
        if not complete:
            sel &= measured
        if np.any(sel):
            blocks.append({"t_start_s": float(a), "t_end_s": float(min(b, t[-1])),
                           **{ax: residual_stats(res[ax][sel]) for ax in ("pitch", "roll")}})
    poses = []
    for a, b in ([(0, rec.n)] if complete else measured_runs(measured)):
        for p in poses_from_record(t[a:b], rec.lengths_mm[a:b], rec.payload_kg[a:b],
                                   np.radians(rec.pitch_measured_deg[a:b]), np.radians(rec.roll_measured_deg[a:b]),
                                   pitch_pred_rad[a:b], roll_pred_rad[a:b], settings.settle_tol_mm, settings.dwell_s):
            poses.append(p if a == 0 else replace(p, first=p.first + a, last=p.last + a))
    if not complete:
        res = {ax: r[measured] for ax, r in res.items()}
    tracker = PoseTracker(model, settings, reference_given)
    for p in poses:
        tracker.add(p)
    estimates, skipped, trackers, ref = tracker.estimates, tracker.skipped, tracker.trackers, tracker.ref
    fit_model = tracker.fit_model
    events = tracker.events()
    return {
        "samples": rec.n,
        "sample_rate_hz": 1.0 / rec.step_s,
        "duration_s": float(t[-1] - t[0]),
        "poses": len(poses),
        "model": model.as_dict(),
        "window_model": fit_model,
        "reference": {"delta_r4_mm": ref["delta_r4_mm"], "delta_r5_mm": ref["delta_r5_mm"],
                      "interval_mm": [list(tr.interval_mm) for tr in trackers] if trackers else None,
                      "source": "identified" if reference_given else "first window"},
        "settings": settings.__dict__,
        "residual": {ax: residual_stats(res[ax]) for ax in ("pitch", "roll")},
        "residual_blocks": blocks,
        "pose_list": [{"pose": i + 1, "t_start_s": p.t_start_s, "t_end_s": p.t_end_s,
                       "pitch_measured_deg": math.degrees(p.pitch_measured_rad),
                       "roll_measured_deg": math.degrees(p.roll_measured_rad),
                       "pitch_residual_deg": math.degrees(p.pitch_measured_rad - p.pitch_predicted_rad),
                       "roll_residual_deg": math.degrees(p.roll_measured_rad - p.roll_predicted_rad),
                       "payload_kg": p.payload_kg} for i, p in enumerate(poses)],
        "estimates": estimates,
        "skipped_windows": skipped,
        "drift_events": events,
    }


def measured_runs(measured: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True in ``measured`` (the samples between a stream's gaps)."""
    m = np.concatenate([[False], np.asarray(measured, dtype=bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


class PoseTracker:
    """Settled poses in, window estimates and drift events out, one pose at a time (``add``): what ``analyse``
    does over a finished record and ``twin shadow --follow`` over a growing one."""

    def __init__(self, model: TableModel, settings: ShadowSettings, reference_given: bool):
        self.model, self.settings, self.reference_given = model, settings, reference_given
        self.mean_delta = None if model.mean_delta4_mm is None else model.mean_deltas_mm()
        plant = model.plant_params()
        self.compliance = max(model.compliance_mm_per_kg, 0.0) if model.compliance_mm_per_kg is not None else \
            G_M_PER_S2 / (2.0 * plant.pulleys_per_side * plant.contact_stiffness_N_per_mm)
        self.fit_model = {"mean_delta_mm": "tied to delta_r/2" if self.mean_delta is None else list(self.mean_delta),
                          "compliance_mm_per_kg": self.compliance}
        self.poses, self.estimates, self.skipped, self.trackers = [], [], [], None
        self.ref = {"delta_r4_mm": model.delta_r4_mm, "delta_r5_mm": model.delta_r5_mm}
        self.new_values = NewValues(self.poses, self.fit_poses, settings.window)
        self._fits = {}

    def fit_poses(self, ps):
        """The fit of the consecutive settled poses ``ps`` (a slice of ``self.poses``), each span fitted once: the
        sliding window and the change-point search (``NewValues``, at every pose until an event re-arms) ask
        for the same spans again and again, and a fit depends on its poses only. At most ``FIT_MEMO`` spans are
        kept (the oldest go first)."""
        key = (id(ps[0]), id(ps[-1]), len(ps)) if ps else None   # the poses stay in self.poses: ids are unique
        hit = self._fits.get(key)
        if hit is None:
            m = self.model
            try:
                hit = fit_side_differences(pose_rows(ps), self.mean_delta, self.compliance, m.L4_mm, m.L5_mm,
                                           (m.delta_r4_mm, m.delta_r5_mm), m.table.pitch, m.table.roll)
            except (ValueError, np.linalg.LinAlgError) as exc:
                hit = exc
            if len(self._fits) >= FIT_MEMO:
                del self._fits[next(iter(self._fits))]
            self._fits[key] = hit
        if isinstance(hit, Exception):
            raise type(hit)(*hit.args)      # a fresh exception each time (no traceback piling up on one)
        return hit

    def add(self, pose) -> list[dict]:
        """Take the next settled pose; returns the drift events it detects (their dicts are updated in place
        with the new value as later poses arrive)."""
        self.poses.append(pose)
        i, n_win = len(self.poses) - 1, self.settings.window
        if i < n_win - 1:
            return []
        window = self.poses[i - n_win + 1:i + 1]
        try:
            est = self.fit_poses(window)
        except (ValueError, np.linalg.LinAlgError) as exc:     # a window the model cannot fit: no estimate
            self.skipped.append({"pose": i + 1, "reason": str(exc)})
            return []
        e = {"time_s": window[-1].t_end_s, "pose": i + 1, "first_pose": i - n_win + 2, "n_poses": n_win,
             "delta_r4_mm": float(est.delta_r_mm[0]), "delta_r4_se_mm": float(est.std_err_mm[0]),
             "delta_r5_mm": float(est.delta_r_mm[1]), "delta_r5_se_mm": float(est.std_err_mm[1]),
             "sigma_mm": est.sigma_mm, "condition_number": est.condition_number}
        ref = self.ref
        if self.trackers is None:
            if self.reference_given:
                intervals = {p: tuple(self.model.ci95_mm[j]) for j, p in enumerate(ref)}
            else:   # no identification given: the table as first recorded (the first window) is the reference
                tq = t95(est.n_rows - 2)
                ref = self.ref = {p: e[p] for p in ref}
                intervals = {p: (e[p] - tq * e[p.replace("_mm", "_se_mm")], e[p] + tq * e[p.replace("_mm", "_se_mm")])
                             for p in ref}
            self.trackers = [DriftTracker(p, ref[p], intervals[p], self.settings.drift_mm) for p in ref]
        self.estimates.append(e)
        found = []
        for tr in self.trackers:
            ev = tr.update(e["time_s"], e[tr.parameter], e["pose"])
            if ev is not None:
                self.new_values.detected(ev, i)
                found.append(ev)
            elif not tr.drifted:
                self.new_values.rearmed(tr.parameter)
        self.new_values.update(i)
        return found

    def events(self) -> list[dict]:
        return sorted((ev for tr in (self.trackers or []) for ev in tr.events),
                      key=lambda ev: (ev["time_s"], ev["parameter"]))


#: spans of settled poses whose fit a shadow keeps (``PoseTracker.fit_poses``): the change-point search over
#: 2 × window poses asks for at most a few hundred distinct spans per event
FIT_MEMO = 4096


class NewValues:
    """The new value of each open drift event: the estimate from the settled poses after the located change point
    (``twin.core.tracking.locate_change``), recomputed at every pose until the parameter re-arms. An event keeps
    ``time_s``/``pose`` of its first detection and ``window_to_mm`` (the straddling window's estimate that
    tripped the rule); ``to_mm``/``to_se_mm`` are the latest new value, from the poses ``estimate_poses``
    [first, last] (1-based) after the change at pose ``change_pose`` (``change_time_s``); ``detected_to_mm`` and
    ``detected_to_se_mm`` the new value at detection."""

    def __init__(self, poses: list, fit, window: int):
        self.poses, self.fit, self.window = poses, fit, window
        self.open = {}          # parameter -> [event, span first, detection pose index]
        self.floor = 0          # no span reaches back across an earlier located change

    def detected(self, ev: dict, i: int) -> None:
        ev["window_to_mm"] = ev["to_mm"]
        ev["to_se_mm"] = None
        self.open[ev["parameter"]] = [ev, max(self.floor, i - 2 * self.window + 1), i]

    def rearmed(self, parameter: str) -> None:
        self.open.pop(parameter, None)

    def update(self, i: int) -> None:
        for parameter, (ev, first, i_det) in self.open.items():
            last_c = min(i, i_det + self.window)      # the change is located within N poses after detection
            c = locate_change(self.poses, self.fit, first, last_c, latest=i_det)
            if c is None or i - c + 1 < MIN_SEGMENT_POSES:
                continue
            try:
                est, start = estimate_after_change(self.poses, self.fit, c, i)
            except (ValueError, np.linalg.LinAlgError):
                continue
            j = ("delta_r4_mm", "delta_r5_mm").index(parameter)
            ev.update({"to_mm": float(est.delta_r_mm[j]), "to_se_mm": float(est.std_err_mm[j]),
                       "change_pose": c + 1, "change_time_s": self.poses[c].t_start_s,
                       "estimate_poses": [start + 1, i + 1], "updated_time_s": self.poses[i].t_end_s})
            if "detected_to_mm" not in ev:
                ev["detected_to_mm"], ev["detected_to_se_mm"] = ev["to_mm"], ev["to_se_mm"]
            self.floor = max(self.floor, c)


def run_shadow(rec: Record, model: TableModel, settings: ShadowSettings, out_dir: Path | None,
               fmu_path: Path, reference_given: bool, live=None) -> dict:
    """Predict, analyse, and with ``out_dir`` write shadow.json, shadow.mcap (+ manifest), shadow.rrd, shadow.png.

    Each file is written atomically (``twin.log.atomic``) in that order: after a failure (a full disk) the files
    before it are complete, the others absent, and no temporary file is left."""
    from ...log.atomic import atomic_path, write_atomic

    files = []
    with contextlib.ExitStack() as stack:
        mcap_tmp = None
        if out_dir is not None:
            out_dir = Path(out_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
            mcap_tmp = stack.enter_context(atomic_path(out_dir / "shadow.mcap"))
            stack.callback(_manifest_of(mcap_tmp).unlink, missing_ok=True)   # the logger's own, rewritten below
        pitch, roll = predict(rec, model, fmu_path, mcap_tmp, {"record": rec.source}, live=live)
        result = analyse(rec, model, pitch, roll, settings, reference_given)
        result["table"] = model.table.name
        man = _manifest_of(mcap_tmp) if mcap_tmp is not None else None
        doc = json.loads(man.read_text(encoding="utf-8")) if man is not None and man.exists() else None
    if out_dir is not None:
        mcap = out_dir / "shadow.mcap"
        if doc is not None:
            doc["log"] = mcap.name
            write_atomic(out_dir / "shadow.manifest.json", json.dumps(texts(doc), indent=2))
        files += ["shadow.mcap", "shadow.manifest.json"]
        from .shadow_replay import shadow_png, shadow_recording

        shadow_recording(mcap, out_dir / "shadow.rrd")
        shadow_png(out_dir / "shadow.png", rec, pitch, roll, result)
        files += ["shadow.rrd", "shadow.png", "shadow.json"]
        result["files"] = files
        result["out"] = str(out_dir)
        write_atomic(out_dir / "shadow.json", json.dumps(texts(result), indent=2))
    return result


def _manifest_of(mcap_path: Path) -> Path:
    from ...log.mcap_log import manifest_path

    return manifest_path(mcap_path)


def human_text(result: dict) -> list[str]:
    r = result["residual"]
    lines = [f"{result['samples']} samples at {result['sample_rate_hz']:.4g} Hz ({result['duration_s']:.1f} s), "
             f"{result['poses']} settled poses; model {result['model']['model']} (Δr4 "
             f"{result['model']['delta_r4_mm']:+.5f}, Δr5 {result['model']['delta_r5_mm']:+.5f} mm)"]
    for ax in ("pitch", "roll"):
        lines.append(f"residual {ax}: bias {r[ax]['bias_deg'] * 1e3:+.2f} mdeg, RMSE {r[ax]['rmse_deg'] * 1e3:.2f} "
                     f"mdeg, max |r| {r[ax]['max_abs_deg'] * 1e3:.2f} mdeg")
    if result["estimates"]:
        e = result["estimates"][-1]
        lines.append(f"last window (poses {e['first_pose']}–{e['pose']}): Δr4 {e['delta_r4_mm']:+.5f} ± "
                     f"{e['delta_r4_se_mm']:.5f} mm, Δr5 {e['delta_r5_mm']:+.5f} ± {e['delta_r5_se_mm']:.5f} mm")
    else:
        lines.append(f"fewer than {result['settings']['window']} settled poses: no window estimate")
    for ev in result["drift_events"]:
        lines.append(drift_line(ev))
    if not result["drift_events"]:
        lines.append("no drift event: the table still matches the model")
    return lines


def drift_line(ev: dict) -> str:
    """One line for a drift event: when it was detected, and the new value with its standard error."""
    line = (f"DRIFT at t = {ev['time_s']:.3f} s (pose {ev['pose']}): {ev['parameter']} {ev['from_mm']:+.5f} -> "
            f"{ev['to_mm']:+.5f}")
    if ev.get("to_se_mm") is not None:
        a, b = ev["estimate_poses"]
        return line + (f" ± {ev['to_se_mm']:.5f} mm (poses {a}–{b}, after the change at pose {ev['change_pose']}, "
                       f"t = {ev['change_time_s']:.3f} s)")
    return line + " mm (window estimate; the new value needs more poses after the change)"
