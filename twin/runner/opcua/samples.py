"""From OPC UA data changes to the record's samples, and from samples to the record's time grid.

``SampleAssembler``: a sample is the set of values that share one SourceTimestamp (the controller writes one
sample's values with one timestamp). Each value arrives as (column, SourceTimestamp [µs since the epoch],
StatusCode, value). A value with a Bad or Uncertain status, or NaN/±inf, is counted and not used. A sample is
complete when every column has a usable value at its timestamp, and is handed on then. A sample still lacking a
column is given up (counted as incomplete, not used) once a later sample is complete: each monitored item's
notifications come in order, so its missing value can no longer come. Also given up: the oldest beyond
``MAX_PENDING`` waiting samples, and all when the connection ends (``flush``). The values current at
subscription, each stamped when it was last written (possibly later than the samples that follow, when the
controller's clock and its samples' stamps differ), are incomplete samples unless the controller wrote them
together.

``TimeGrid``: the complete samples in time order, at the record's constant interval (``rate_hz`` of the node
map, else the first interval). A sample whose timestamp is the last one's is repeated, an earlier one out of
order, one off the interval's grid (±0.1 %, as ``check_record``) off grid: each counted and not used. A sample
k intervals after the last one (k ≥ 2) follows a *gap* of k − 1 missing samples: stated in ``gaps`` (start,
end [s], samples missing), never bridged: the record's grid holds the missing samples as held strokes and
payload with NaN angles (no residual, no settled pose spans them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

#: samples waiting for a column at most; beyond it the oldest is given up (incomplete)
MAX_PENDING = 4096
#: a value's StatusCode: the severity bits (Part 4 §7.39): 00 Good, 01 Uncertain, 10/11 Bad
_SEVERITY_MASK = 0xC0000000
_UNCERTAIN = 0x40000000


@dataclass
class Counts:
    """What a stream received and did not use (values and samples)."""

    values: int = 0                 # data changes received
    bad_status: int = 0             # values with a Bad StatusCode
    uncertain_status: int = 0       # values with an Uncertain StatusCode
    not_finite: int = 0             # values NaN or ±inf (or not a number)
    repeated_values: int = 0        # a second value of a column at a timestamp that still waits
    incomplete: int = 0             # samples given up for a missing column
    repeated: int = 0               # complete samples at the timestamp of the last used one
    out_of_order: int = 0           # complete samples earlier than the last used one
    off_grid: int = 0               # complete samples off the record's interval
    invalid: int = 0                # complete samples outside the mechanism (end stops), negative payload
    used: int = 0                   # samples the shadow used

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class SampleAssembler:
    """Values in (``add``), complete samples out: (timestamp [µs], values in column order)."""

    def __init__(self, n_columns: int, counts: Counts | None = None):
        self.n = n_columns
        self.counts = counts or Counts()
        self.pending: dict[int, list] = {}          # timestamp -> values (None: not yet)

    def add(self, column: int, ts_us: int, status: int, value) -> list:
        c = self.counts
        c.values += 1
        sev = status & _SEVERITY_MASK
        if sev & 0x80000000:
            c.bad_status += 1
            return []
        if sev == _UNCERTAIN:
            c.uncertain_status += 1
            return []
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            c.not_finite += 1
            return []
        g = self.pending.get(ts_us)
        if g is None:
            g = self.pending[ts_us] = [None] * self.n
            if len(self.pending) > MAX_PENDING:
                del self.pending[min(self.pending)]
                c.incomplete += 1
        if g[column] is not None:
            c.repeated_values += 1
            return []
        g[column] = float(value)
        if any(v is None for v in g):
            return []
        del self.pending[ts_us]
        older = [t for t in self.pending if t < ts_us]
        for t in older:
            del self.pending[t]
        c.incomplete += len(older)
        return [(ts_us, g)]

    def flush(self) -> None:
        """The connection ended: every waiting sample is given up."""
        self.counts.incomplete += len(self.pending)
        self.pending.clear()


@dataclass
class Gap:
    start_s: float          # time_s of the last sample before the gap
    end_s: float            # time_s of the first sample after it
    missing: int            # samples missing where the timestamps say

    def as_dict(self) -> dict:
        return {"start_s": self.start_s, "end_s": self.end_s, "missing": self.missing}


@dataclass
class TimeGrid:
    """Complete samples (rows in ``RECORD_COLUMNS`` order, time_s first) placed on the record's constant interval."""

    step_s: float | None = None             # the declared interval, else set from the first one
    counts: Counts = field(default_factory=Counts)
    derived: bool = False                   # step_s was taken from the first interval
    gaps: list = field(default_factory=list)
    last_ts_us: int | None = None           # SourceTimestamp of the last used sample
    last_time_s: float | None = None

    def place(self, ts_us: int, time_s: float) -> int | None:
        """How many intervals after the last used sample this one is (1: the next, k ≥ 2: after a gap of k − 1;
        0 for the first sample), or None when it is not used (repeated, out of order, off grid; counted)."""
        c = self.counts
        if self.last_ts_us is not None:
            if ts_us == self.last_ts_us:
                c.repeated += 1
                return None
            if ts_us < self.last_ts_us:
                c.out_of_order += 1
                return None
        if self.last_time_s is None:
            return 0
        dt = time_s - self.last_time_s
        if dt <= 0:
            c.out_of_order += 1
            return None
        if self.step_s is None:
            return 1            # the first interval is the record's (the caller sets step_s)
        k = max(1, round(dt / self.step_s))
        if abs(dt - k * self.step_s) > 1e-3 * self.step_s * (1 if k == 1 else k) + 1e-9:
            m = round(self.step_s / dt)
            if self.derived and m >= 2 and abs(m * dt - self.step_s) <= 1e-3 * self.step_s + 1e-9:
                from ..inputs.data import DataError     # the first interval held a gap: the rate is a guess no more

                raise DataError(f"the samples come every {dt:.6g} s, but the first interval (taken as the rate) was "
                                f"{self.step_s:.6g} s: samples were missing there; give the rate as [sampling] "
                                f"rate_hz in the node map")
            c.off_grid += 1
            return None
        return k

    def used(self, ts_us: int, time_s: float, k: int) -> None:
        if k >= 2:
            self.gaps.append(Gap(self.last_time_s, time_s, k - 1))
        self.last_ts_us, self.last_time_s = ts_us, time_s
        self.counts.used += 1
