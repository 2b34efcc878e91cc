"""``twin shadow --opcua URL --nodes NODES.toml``: the twin beside a controller's live values.

The controller's values come over an OPC UA subscription (``client.ControllerStream``), are grouped into samples
by SourceTimestamp (``samples.SampleAssembler``) and placed on the record's time grid (``samples.TimeGrid``);
``time_s`` is the SourceTimestamp from the first used sample on (unless a ``time_s`` node is mapped). Each used
sample is checked as ``check_record`` checks a record (strokes within the end stops, payload ≥ 0; a sample
that is not is counted as invalid and not used), written to the run's log as it comes (``recordlog``), and fed
to the engine of ``twin shadow --follow`` (``field.follow.LiveTracker``: the settled-pose detector and the
offline analysis' ``PoseTracker``), so a drift event is printed as soon as the pose that trips it has ended,
with its new value. A gap (samples missing where the timestamps say) ends the current settled run, as the end
of a record does.

The follow ends when no new sample came for ``idle_s`` (through reconnections: a server that goes away is
connected again, with a bounded backoff, while ``idle_s`` allows), on Ctrl-C or SIGTERM (a flag, taken between
samples), or when the record's grid holds ``LIMITS["shadow: record samples"]`` samples. The results are those
of ``run_shadow`` on the samples received: without a gap exactly the offline ``twin shadow`` of the run's log
``record.mcap``; with gaps, the missing samples are NaN measurements on the grid (left out of every statistic,
no pose spans them) and ``gaps`` states each. ``stream`` says what was received and not used.
"""
from __future__ import annotations

import math
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..field.follow import LiveTracker
from ..field.shadow import LENGTHS, RECORD_COLUMNS, Record, ShadowSettings, drift_line
from ..inputs.data import DataError
from .nodemap import NodeMap
from .samples import Counts, SampleAssembler, TimeGrid


@dataclass
class StreamState:
    """What happened while following: the grid's rows, the events printed live, reconnections, the end."""

    rows: list = field(default_factory=list)         # the record's grid (missing samples: NaN angles)
    measured: list = field(default_factory=list)     # the used samples only (the live engine's rows)
    grid_ts: list = field(default_factory=list)      # SourceTimestamp [µs] of each grid row (None: missing)
    live_events: list = field(default_factory=list)  # (event, samples used when printed)
    reconnects: list = field(default_factory=list)   # {"lost_after_samples", "reason", "reconnected"}
    counts: Counts = field(default_factory=Counts)
    no_timestamp: int = 0
    ended: str = "idle"
    invalid_first: str | None = None


class ShadowStream:
    """See the module docstring. ``say`` prints a line (events: as detected), ``publish`` (optional,
    ``server.ShadowPublisher``) gets ``feed(grid rows, their timestamps)`` after each batch, ``event(ev)`` and
    ``estimate(e)`` calls: a server of the live values."""

    def __init__(self, url: str, nodemap: NodeMap, security, model, settings: ShadowSettings, reference_given: bool,
                 idle_s: float, reconnect_max_s: float, say=print, warn=print, record_log=None, publish=None,
                 clock=time.monotonic, max_samples: int | None = None):
        from ..inputs.scenario import LIMITS

        self.url, self.nodemap, self.security = url, nodemap, security
        self.model, self.settings = model, settings
        self.idle_s, self.reconnect_max_s = idle_s, reconnect_max_s
        self.say, self.warn, self.log, self.publish, self.clock = say, warn, record_log, publish, clock
        self.max_samples = max_samples or LIMITS["shadow: record samples"].hi
        self.st = StreamState()
        self.asm = SampleAssembler(len(nodemap.nodes), self.st.counts)
        step = 1.0 / nodemap.rate_hz if nodemap.rate_hz else None
        self.grid = TimeGrid(step, self.st.counts)
        self.live = LiveTracker(self.st.measured, model, settings, reference_given, step)
        cols = nodemap.columns
        self._time_col = cols.index("time_s") if "time_s" in cols else None
        self._order = [cols.index(c) for c in RECORD_COLUMNS if c != "time_s"]
        self._ts0 = None
        self.full = False

    # -- samples --------------------------------------------------------------------------------------------
    def _row(self, ts_us: int, values: list) -> list:
        if self._time_col is not None:
            t = values[self._time_col]
        else:
            t = 0.0 if self._ts0 is None else (ts_us - self._ts0) * 1e-6
        return [float(t), *(values[j] for j in self._order)]

    def _problem(self, row) -> str | None:
        table = self.model.table
        for j, name in enumerate(LENGTHS):
            g = table.layers["pitch" if "pitch" in name else "roll"]
            v = row[1 + j]
            if not g.end_stop_min_mm <= v <= g.end_stop_max_mm:
                return (f"{name}: {v:.4f} mm is outside the mechanism (end stops [{g.end_stop_min_mm:.1f}, "
                        f"{g.end_stop_max_mm:.1f}] mm)")
        if row[5] < 0:
            return f"payload_kg: {row[5]!r} is negative"
        return None

    def take(self, ts_us: int, values: list) -> list[dict]:
        """One complete sample; the drift events it detects."""
        st, grid = self.st, self.grid
        row = self._row(ts_us, values)
        try:
            k = grid.place(ts_us, row[0])
        except DataError as exc:
            raise DataError(f"{self.url}: {exc}") from None
        if k is None:
            return []
        problem = self._problem(row)
        if problem is not None:
            st.counts.invalid += 1
            if st.invalid_first is None:
                st.invalid_first = f"{self.url}: sample at t = {row[0]:.6f} s: {problem}"
                self.warn(f"twin: warning: {st.invalid_first}; such samples are counted and not used")
            return []
        events = []
        if k == 1 and grid.step_s is None:
            from ..inputs.scenario import LIMITS

            rate = 1.0 / (row[0] - grid.last_time_s)
            lim = LIMITS["shadow --opcua: rate_hz"]
            if (msg := lim.problem(rate)):
                raise DataError(f"{self.url}: the samples' rate {rate:.6g} Hz (their first interval): {msg}; set "
                                f"[sampling] rate_hz in {self.nodemap.source} if the first interval is not the rate")
            grid.step_s, grid.derived = row[0] - grid.last_time_s, True
            self.live.step_s = grid.step_s
        if k >= 2:
            if len(st.rows) + k > self.max_samples:
                self.full = True
                return []
            last = st.rows[-1]
            for j in range(1, k):
                st.rows.append([last[0] + j * grid.step_s, *last[1:6], math.nan, math.nan])
                st.grid_ts.append(None)
            events += self.live.gap()
        elif len(st.rows) + 1 > self.max_samples:
            self.full = True
            return []
        if self._ts0 is None:
            self._ts0 = ts_us
        grid.used(ts_us, row[0], k)
        st.rows.append(row)
        st.measured.append(row)
        st.grid_ts.append(ts_us)
        if self.log is not None:
            self.log.write(row)
        events += self.live.update()
        return events

    # -- the follow -----------------------------------------------------------------------------------------
    def run(self) -> StreamState:
        """Follow until idle, interrupted or full; raises DataError for an unreachable URL or a bad node."""
        from .client import ControllerStream

        st = self.st
        stream = ControllerStream(self.url, self.nodemap, self.security, self.reconnect_max_s)
        stopped = []
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda signum, frame: stopped.append(signum))
        try:
            stream.start(should_stop=lambda: bool(stopped))
        except BaseException:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            raise
        self.warn(f"twin: {self.url}: connected; {len(self.nodemap.nodes)} nodes subscribed")
        new_at = self.clock()
        connected = True
        served = 0              # window estimates served
        try:
            while True:
                if stopped:
                    st.ended = "interrupted"
                    break
                if self.full:
                    st.ended = "full"
                    break
                if self.clock() - new_at >= self.idle_s:
                    st.ended = "idle"
                    break
                try:
                    item = stream.out.get(timeout=0.05)
                except queue.Empty:
                    continue
                if self._values(item):
                    new_at = self.clock()
                    if self.publish is not None and len(st.rows) >= 2:
                        self.publish.feed(st.rows, st.grid_ts)
                        estimates = self.live.tracker.estimates
                        if len(estimates) > served:
                            served = len(estimates)
                            self.publish.estimate(estimates[-1])
                kind = item[0]
                if kind == "lost":
                    self.asm.flush()
                    connected = False
                    st.reconnects.append({"lost_after_samples": st.counts.used, "reason": item[1],
                                          "reconnected": False})
                    left = max(0.0, self.idle_s - (self.clock() - new_at))
                    self.warn(f"twin: warning: {self.url}: connection lost ({item[1]}); reconnecting for up to "
                              f"{left:.1f} s (--idle-s)")
                elif kind == "connected" and not connected:
                    connected = True
                    if st.reconnects:
                        st.reconnects[-1]["reconnected"] = True
                    self.warn(f"twin: {self.url}: reconnected after {st.counts.used} samples")
                elif kind == "fatal":
                    raise item[1]
        finally:
            stream.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        while not self.full:        # the values already received are used; the connection is read no further
            try:
                self._values(stream.out.get_nowait())
            except queue.Empty:
                break
        self.asm.flush()            # the samples still waiting for a column are incomplete
        return st

    def _values(self, item) -> bool:
        """Take a ("values", batch) item of the client; whether it gave a new used sample."""
        if item[0] != "values":
            return False
        st = self.st
        used = st.counts.used
        for col, ts, status, value in item[1]:
            if ts is None:
                st.no_timestamp += 1
                st.counts.values += 1
                continue
            for ts_done, vals in self.asm.add(col, ts, status, value):
                self._events(self.take(ts_done, vals))
                if self.full:
                    break
            if self.full:
                break
        if self.log is not None:
            self.log.flush()
        return st.counts.used > used

    def _events(self, events) -> None:
        for ev in events:
            self.st.live_events.append((ev, self.st.counts.used))
            self.say(f"{drift_line(ev)} [live: {self.st.counts.used} samples received]")
            if self.publish is not None:
                self.publish.event(ev)

    # -- the record -----------------------------------------------------------------------------------------
    def record(self) -> Record:
        st = self.st
        if st.counts.used < 2:
            raise DataError(f"{self.url}: {st.counts.used} usable samples received before the follow ended "
                            f"({st.ended}); a record needs at least 2")
        a = np.array(st.rows, dtype=float)
        where, i = [], 0
        for r in st.rows:
            if math.isnan(r[6]):
                where.append(f"{self.url}: missing sample (gap)")
            else:
                i += 1
                where.append(f"{self.url}: sample {i}")
        return Record(a[:, 0].copy(), a[:, 1:5].copy(), a[:, 5].copy(), a[:, 6].copy(), a[:, 7].copy(), where,
                      self.url)

    def stream_summary(self) -> dict:
        """The ``stream`` block of the results: what came, what was not used, gaps, reconnections, the end."""
        st = self.st
        return {"url": self.url, "nodes": self.nodemap.source, "ended": st.ended,
                "sample_interval_s": self.grid.step_s, "counts": {**st.counts.as_dict(), "no_timestamp":
                                                                  st.no_timestamp},
                "gaps": [g.as_dict() for g in self.grid.gaps],
                "missing_samples": sum(g.missing for g in self.grid.gaps),
                "reconnects": st.reconnects, "drift_events_live": len(st.live_events),
                "first_invalid": st.invalid_first}


#: why a stream ended, as the summary line says it
ENDED = {"idle": "nothing new for {idle_s:g} s", "interrupted": "interrupted (Ctrl-C or SIGTERM)",
         "full": "the record is full"}


def stream_line(url: str, st: StreamState, summary: dict, idle_s: float) -> str:
    """The one line that sums up what a stream received (counts of ``st``, gaps of ``summary``)."""
    c = st.counts
    return (f"followed {url}: {c.used} samples used, {summary['missing_samples']} missing in "
            f"{len(summary['gaps'])} gap(s), {c.incomplete} incomplete, {c.bad_status + c.uncertain_status} values "
            f"with a Bad/Uncertain status, {c.not_finite} not finite, {c.repeated} repeated, {c.out_of_order} out "
            f"of order; {len(st.live_events)} drift event(s) printed live; ended: "
            f"{ENDED[st.ended].format(idle_s=idle_s)}")


def shadow_of_stream(stream: ShadowStream, st: StreamState, model, settings: ShadowSettings, out: Path | None,
                     fmu: Path, reference_given: bool) -> dict:
    """The offline shadow (``field.shadow.run_shadow``) of the samples a finished ``stream`` received, with the
    stream's facts (``stream``: counts and ``gaps``; with gaps, ``samples`` is what was received and
    ``samples_on_grid`` the grid the shadow ran on); with ``out``, ``shadow.json`` is written there (atomically)
    beside the shadow's files and the stream's ``record.mcap``."""
    import json

    from ...log.atomic import write_atomic
    from ...log.safetext import texts
    from ..field.shadow import run_shadow

    summary = stream.stream_summary()
    result = run_shadow(stream.record(), model, settings, out, fmu, reference_given=reference_given)
    result["stream"] = summary
    result["gaps"] = summary["gaps"]
    if summary["gaps"]:
        result["samples_on_grid"], result["samples"] = result["samples"], st.counts.used
    if out is not None:
        result["files"] = ["record.mcap", *result["files"]]
        write_atomic(out / "shadow.json", json.dumps(texts(result), indent=2))
    return result
