"""`twin shadow --follow RECORD`: the twin beside a record that another process is still writing.

The record (CSV or MCAP, the formats of ``twin.runner.field.shadow``) is polled every ``poll_s``; each poll reads at
most ``MAX_READ_BYTES`` of what was appended. CSV: complete lines only (a partial last line is kept until its
newline arrives). MCAP: complete records only (a chunk still being written is waited for); schemas, channels and
/record messages are taken from chunks and from top-level records alike, and a Footer ends the record. Every new
sample is checked (as ``check_record`` checks a whole record: finite, time increasing at the record's constant
interval, strokes inside the mechanism, payload ≥ 0) and fed to the settled-pose detector
(``twin.core.tracking.SettledSegmenter``); every settled pose goes to the same ``PoseTracker`` the offline
analysis uses, so a drift event is printed as soon as the pose that trips it has ended (the sample after it,
and at most one poll later), with its new value.

The follow ends when the record has not grown for ``idle_s``, at an MCAP Footer, or on Ctrl-C; the results are
then those of an offline ``twin shadow`` of the record as read (``run_shadow``: prediction by the SwingTable
FMU, residuals, estimates, events, files). Outcomes of a record that misbehaves: a last CSV line without its
newline that does not parse is reported and left out; a record that shrinks or whose beginning changes
(truncated, rewritten) ends the follow with exit 2 and the message, nothing written.

Memory: the samples read (as an offline shadow holds its record), the current settled run, one read buffer of at
most ``MAX_READ_BYTES`` plus one partial line or record.
"""
from __future__ import annotations

import csv
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.tracking import Pose, SettledSegmenter
from ..inputs.data import DataError
from .shadow import (LENGTHS, RECORD_COLUMNS, RECORD_TOPIC, PoseTracker, Record, ShadowSettings, record_from_rows,
                     check_record)

MAX_READ_BYTES = 4 * 1024 * 1024
#: the longest CSV line or MCAP record waited for [bytes]; beyond it the record is refused
MAX_PENDING_BYTES = 64 * 1024 * 1024
PREFIX_BYTES = 256
MCAP_MAGIC = b"\x89MCAP0\r\n"


class Rewritten(DataError):
    """The followed record shrank or its beginning changed."""


class _Tail:
    """Bytes appended to a file since the last poll; detects a truncation or a rewrite of its beginning."""

    def __init__(self, path: Path):
        self.path = path
        self.offset = 0
        self.prefix = b""

    def read(self) -> bytes:
        try:
            size = os.stat(self.path).st_size
        except FileNotFoundError:
            raise Rewritten(f"{self.path}: the record was removed while followed") from None
        if size < self.offset:
            raise Rewritten(f"{self.path}: the record was truncated while followed ({self.offset} bytes read, "
                            f"{size} now): its writer started it again? Follow it again")
        with open(self.path, "rb") as fh:
            if self.prefix:
                if fh.read(len(self.prefix)) != self.prefix:
                    raise Rewritten(f"{self.path}: the record was rewritten while followed (its first "
                                    f"{len(self.prefix)} bytes changed): follow it again")
            if size == self.offset:
                return b""
            fh.seek(self.offset)
            data = fh.read(min(size - self.offset, MAX_READ_BYTES))
        if len(self.prefix) < PREFIX_BYTES:
            self.prefix = (self.prefix + data)[:PREFIX_BYTES]
        self.offset += len(data)
        return data


class CsvFollower:
    """Complete rows of a growing CSV record: ``poll()`` → list of (where, row of RECORD_COLUMNS floats)."""

    def __init__(self, path: Path):
        self.path = path
        self.tail = _Tail(path)
        self.pending = b""
        self.lineno = 0
        self.idx = None
        self.width = None
        self.ended = False

    def poll(self) -> list:
        data = self.tail.read()
        if not data:
            return []
        buf = self.pending + data
        lines = buf.split(b"\n")
        self.pending = lines.pop()
        if len(self.pending) > MAX_PENDING_BYTES:
            raise DataError(f"{self.path}:{self.lineno + 1}: a line longer than {MAX_PENDING_BYTES} bytes")
        return [r for r in (self._line(raw) for raw in lines) if r is not None]

    def _line(self, raw: bytes):
        self.lineno += 1
        where = f"{self.path}:{self.lineno}"
        try:
            text = raw.decode("utf-8-sig" if self.lineno == 1 else "utf-8").rstrip("\r")
        except UnicodeDecodeError as exc:
            raise DataError(f"{where}: not UTF-8 text ({exc.reason})") from None
        if "\x00" in text:
            raise DataError(f"{where}: not a CSV text line (contains NUL bytes)")
        if not text.strip():
            return None
        cells = next(csv.reader([text]))
        if self.idx is None:
            header = [h.strip() for h in cells]
            missing = [c for c in RECORD_COLUMNS if c not in header]
            if missing:
                raise DataError(f"{where}: missing column(s) {', '.join(missing)} (header: {', '.join(header)})")
            self.idx = [header.index(c) for c in RECORD_COLUMNS]
            self.width = len(header)
            return None
        if len(cells) != self.width:
            raise DataError(f"{where}: {len(cells)} cells, the header has {self.width}")
        row = []
        for c, j in zip(RECORD_COLUMNS, self.idx):
            cell = cells[j].strip()
            try:
                row.append(float(cell))
            except ValueError:
                raise DataError(f"{where}: {c}: {cell!r} is not a number") from None
        return where, row

    def finish(self) -> tuple[list, str | None]:
        """At the end: the last line if it has no newline but is a complete row (an offline reader takes it),
        else a note saying it was left out."""
        if not self.pending.strip():
            return [], None
        raw, self.pending = self.pending, b""
        try:
            got = self._line(raw)
        except DataError as exc:
            return [], (f"{self.path}:{self.lineno}: the last line is incomplete (the writer stopped mid-line: "
                        f"{str(exc).split(': ', 1)[-1]}); left out")
        return ([got] if got else []), None


class McapFollower:
    """/record samples of a growing MCAP record, complete records only."""

    def __init__(self, path: Path):
        from mcap_protobuf.decoder import DecoderFactory

        self.path = path
        self.tail = _Tail(path)
        self.pending = b""
        self.magic = False
        self.schemas, self.channels, self.decoders = {}, {}, {}
        self.factory = DecoderFactory()
        self.count = 0
        self.ended = False

    def poll(self) -> list:
        data = self.tail.read()
        if not data:
            return []
        buf = self.pending + data
        pos = 0
        if not self.magic:
            if len(buf) < len(MCAP_MAGIC):
                self.pending = buf
                return []
            if buf[:len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise DataError(f"{self.path}: not an MCAP file (bad magic)")
            self.magic, pos = True, len(MCAP_MAGIC)
        end = pos
        while end + 9 <= len(buf) and not self.ended:      # opcode (1) + length (8) + content
            length = int.from_bytes(buf[end + 1:end + 9], "little")
            if length > MAX_PENDING_BYTES:
                raise DataError(f"{self.path}: a record of {length} bytes at byte {self.tail.offset - len(buf) + end} "
                                f"(at most {MAX_PENDING_BYTES})")
            if end + 9 + length > len(buf):
                break
            if buf[end] == 0x02:       # Footer: the writer finished
                self.ended = True
            end += 9 + length
        self.pending = buf[end:]
        return self._records(buf[pos:end]) if end > pos else []

    def _records(self, data: bytes) -> list:
        from mcap.exceptions import EndOfFile, McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        out = []
        try:
            for r in StreamReader(io.BytesIO(data), skip_magic=True).records:
                if isinstance(r, Schema):
                    self.schemas[r.id] = r
                elif isinstance(r, Channel):
                    self.channels[r.id] = r
                elif isinstance(r, Message):
                    ch = self.channels.get(r.channel_id)
                    if ch is None or ch.topic != RECORD_TOPIC:
                        continue
                    dec = self.decoders.get(ch.id)
                    if dec is None:
                        dec = self.decoders[ch.id] = self.factory.decoder_for(ch.message_encoding,
                                                                              self.schemas.get(ch.schema_id))
                        if dec is None:
                            raise DataError(f"{self.path}: {RECORD_TOPIC}: cannot decode {ch.message_encoding!r}")
                    m = dec(r.data)
                    self.count += 1
                    try:
                        row = [float(getattr(m, c)) for c in RECORD_COLUMNS]
                    except AttributeError as exc:
                        raise DataError(f"{self.path}: {RECORD_TOPIC}: message lacks field {exc.name}") from None
                    out.append((f"{self.path}: {RECORD_TOPIC} message {self.count}", row))
        except EndOfFile:       # after the last complete record handed over
            pass
        except McapError as exc:
            raise DataError(f"{self.path}: damaged MCAP record: {type(exc).__name__} {exc}") from None
        return out

    def finish(self) -> tuple[list, str | None]:
        if self.pending and not self.ended:
            return [], (f"{self.path}: the last {len(self.pending)} bytes are an unfinished MCAP record (the "
                        f"writer stopped mid-record); left out")
        return [], None


class _Growing:
    """The measured angles read so far, indexable by sample as ``shadow_values`` indexes a Record."""

    def __init__(self, rows: list):
        self.rows = rows
        self.pitch_measured_deg = _Column(rows, 6)
        self.roll_measured_deg = _Column(rows, 7)


class _Column:
    def __init__(self, rows, j):
        self.rows, self.j = rows, j

    def __getitem__(self, k):
        return self.rows[k][self.j]


class LivePredictor:
    """The SwingTable FMU stepped sample by sample while the record grows (as ``shadow.predict`` steps it over a
    finished record, at the record's first interval), with a live stream as its observer: ``twin shadow --follow
    --live`` shows measured, predicted and residual angles as they arrive. The final results come from the
    offline prediction when the follow ends."""

    def __init__(self, model, fmu_path: Path, live):
        self.model, self.fmu_path, self.live = model, Path(fmu_path), live
        self.master = self.stream = None
        self.done = 0                     # samples stepped (the first is the initial state)

    def feed(self, rows: list) -> None:
        from ...cosim.master import Master
        from ...cosim.ssp import Component, SystemDescription
        from ...fmu.ssp import parameter_bindings

        if self.master is None:
            if len(rows) < 2:
                return
            step = rows[1][0] - rows[0][0]
            params = parameter_bindings(self.model.plant_params(), table=self.model.table)["table"]
            params.update({name: float(rows[0][1 + j]) for j, name in enumerate(LENGTHS)})
            params["payload_kg"] = float(rows[0][5])
            system = SystemDescription("shadow", {"table": Component("table", self.fmu_path, {})}, [], step)
            m = self.master = Master(system, step_s=step, order=["table"], parameters={"table": params})
            m.time_offset_s = float(rows[0][0])
            pred = {"pitch": m.index("table", "pitch_measured_rad"), "roll": m.index("table", "roll_measured_rad")}
            self.stream = self.live(_Growing(rows), pred)
            m.observers = [self.stream]
            m.initialize()
            self.done = 1
        m = self.master
        while self.done < len(rows):
            row = rows[self.done]
            for j, name in enumerate(LENGTHS):
                m.set_input("table", name, float(row[1 + j]))
            m.set_input("table", "payload_kg", float(row[5]))
            m.step()
            self.done += 1

    def close(self, status: str = "ok") -> None:
        if self.master is not None:
            self.master.terminate(status)
        if self.stream is not None:
            self.stream.close(status)


class LiveTracker:
    """Settled poses and drift events of samples that arrive one at a time: the engine of ``twin shadow
    --follow`` and ``twin shadow --opcua``. ``rows`` is the caller's list of samples (``RECORD_COLUMNS`` order),
    to which it appends; ``update()`` feeds the samples appended since the last call to the settled-pose
    detector (``SettledSegmenter``, the offline rule; its interval is ``step_s``, else the first interval of the
    segment) and every settled pose to the offline analysis' ``PoseTracker``, and returns the drift events
    detected. ``gap()`` says that samples are missing after the last one: the settled run that it ends is
    closed as the end of a record closes it, and the detection starts again with the next sample (no pose
    spans a gap)."""

    def __init__(self, rows: list, model, settings: ShadowSettings, reference_given: bool,
                 step_s: float | None = None):
        self.rows, self.settings, self.step_s = rows, settings, step_s
        self.tracker = PoseTracker(model, settings, reference_given)
        self.seg = None
        self.base = 0           # first sample of the current segment (after the last gap)
        self.fed = 0            # samples fed

    def update(self) -> list[dict]:
        out = []
        rows = self.rows
        while self.fed < len(rows):
            if self.seg is None:
                if self.step_s is None and len(rows) - self.base < 2:
                    break
                step = self.step_s if self.step_s is not None else rows[self.base + 1][0] - rows[self.base][0]
                self.seg = SettledSegmenter(step, self.settings.settle_tol_mm, self.settings.dwell_s)
            row = rows[self.fed]
            self.fed += 1
            out += self._closed(self.seg.feed(row[0], row[1:5], row[5]))
        return out

    def gap(self) -> list[dict]:
        out = self.update()
        if self.seg is not None:
            out += self._closed(self.seg.finish())
        self.seg, self.base = None, len(self.rows)
        return out

    def _closed(self, segments) -> list[dict]:
        out = []
        for a, b in segments:
            out += self.tracker.add(_pose(self.rows, self.base + a, self.base + b))
        return out


@dataclass
class FollowState:
    rows: list = field(default_factory=list)
    where: list = field(default_factory=list)
    live_events: list = field(default_factory=list)     # (event, samples read when it was printed)
    ended: str = "idle"
    note: str | None = None


def follow_record(path: Path, model, settings: ShadowSettings, reference_given: bool, idle_s: float, poll_s: float,
                  say=print, clock=time.monotonic, live=None, fmu_path: Path | None = None) -> tuple[Record, FollowState]:
    """Follow ``path`` until it stops growing for ``idle_s`` (or a Footer, or Ctrl-C); print each drift event
    through ``say`` when it is detected; with ``live`` (a shadow stream factory) and ``fmu_path``, stream the
    twin beside the samples as they arrive (``LivePredictor``). Returns the record as read and what happened."""
    from .shadow import drift_line

    follower = McapFollower(path) if path.suffix.lower() == ".mcap" else CsvFollower(path)
    st = FollowState()
    live_tracker = LiveTracker(st.rows, model, settings, reference_given)
    grown = clock()

    stopped = []                # signals received: the follow ends between samples, nothing is lost

    def take(new):
        for where, row in new:
            prev = (st.rows[-1:], st.where[-1:])
            check_record(record_from_rows(np.array(prev[0] + [row]), prev[1] + [where], str(path)), model.table) if st.rows \
                else _check_first(row, where, path)
            st.rows.append(row)
            st.where.append(where)
            if len(st.rows) >= 3:     # the record's interval is its first one: every later one must match it
                step, dt = st.rows[1][0] - st.rows[0][0], st.rows[-1][0] - st.rows[-2][0]
                if abs(dt - step) > 1e-3 * step + 1e-9:
                    raise DataError(f"{where}: time_s: interval {dt:.6g} s differs from the record's {step:.6g} s; "
                                    f"the record must have a constant sample rate")
            if stopped:               # stopping: the rest is only read (the results come from the offline analysis)
                continue
            for ev in live_tracker.update():
                st.live_events.append((ev, len(st.rows)))
                say(f"{drift_line(ev)} [live: {len(st.rows)} samples read]")

    import signal
    import threading

    previous = {}
    if threading.current_thread() is threading.main_thread():   # a flag, not KeyboardInterrupt: C code (the
        for sig in (signal.SIGINT, signal.SIGTERM):              # least-squares fits) cannot swallow it
            previous[sig] = signal.signal(sig, lambda signum, frame: stopped.append(signum))
    predictor = LivePredictor(model, fmu_path, live) if live is not None else None
    try:
        while True:
            if stopped:
                st.ended = "interrupted"
                while True:           # what is already written is read to its last complete line or record
                    rest = follower.poll()
                    if not rest:
                        break
                    take(rest)
                break
            new = follower.poll()
            if new:
                take(new)
                if predictor is not None and not stopped:
                    predictor.feed(st.rows)
                grown = clock()
            elif follower.ended:
                st.ended = "footer"
                break
            elif clock() - grown >= idle_s:
                st.ended = "idle"
                break
            else:
                time.sleep(poll_s)
        last, st.note = follower.finish()
        if last:
            take(last)
            if predictor is not None and not stopped:
                predictor.feed(st.rows)
    finally:
        if predictor is not None:
            predictor.close("ok")
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if len(st.rows) < 2:
        raise DataError(f"{path}: {len(st.rows)} samples read before the record stopped growing; a record needs "
                        f"at least 2")
    rec = record_from_rows(np.array(st.rows, dtype=float), st.where, str(path))
    check_record(rec, model.table)
    return rec, st


def _check_first(row, where, path) -> None:
    for c, v in zip(RECORD_COLUMNS, row):
        if not math.isfinite(v):
            raise DataError(f"{where}: {c}: {v!r} is not a finite number")


def _pose(rows: list, a: int, b: int) -> Pose:
    """A settled pose's means over samples a…b (predicted angles unknown while following: NaN)."""
    seg = np.array(rows[a:b + 1], dtype=float)
    return Pose(a, b, float(seg[0, 0]), float(seg[-1, 0]), tuple(float(v) for v in seg[:, 1:5].mean(axis=0)),
                float(seg[:, 5].mean()), float(np.radians(seg[:, 6]).mean()), float(np.radians(seg[:, 7]).mean()),
                math.nan, math.nan)
