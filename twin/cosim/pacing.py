"""Pacing a co-simulation to the wall clock: an observer of the master that sleeps after each step until the
step's deadline, and measures how late each step was.

Knows the master's observer interface only (``on_start``, ``on_step``, ``on_end``; ``time_offset_s + time_s`` is
the run's simulated time), nothing of the table. The master's step loop is untouched: an unpaced run has no pacer
among its observers, so pacing costs nothing when it is off, and a paced run computes exactly the same values
(the pacer reads the time and sleeps, nothing else).

Deadlines: step k of a session ends at ``wall_anchor + (t_k − t_anchor) / factor`` [s] (``time.perf_counter``);
the anchor is the session start, moved later when a session starts behind its schedule (the set-up of a new
session — loading FMUs — is not simulated time and is not counted as lateness). A step that is done before its
deadline sleeps until it; its lateness is the time past the deadline when the sleep returns (the sleep's
overshoot, tens of µs on Linux). A step done after its deadline does not sleep; later steps keep their
deadlines, so a slow stretch is caught up when the machine can. A *missed deadline* is a step that ends more than
one paced step period (``step_s / factor``) after its deadline. When the lateness exceeds ``WARN_LATE_S`` the
pacer says once, through ``warn``, that the machine cannot keep the pace.

Lateness statistics (p50/p99 from a fixed histogram of ``HIST_BINS`` log-spaced bins from 1 µs to 100 s, ≈ 4 %
resolution; max exact) use bounded memory whatever the run's length.
"""
from __future__ import annotations

import math
import time

import numpy as np

#: pace factors accepted (1.0 = real time, 0.5 = half speed, 2.0 = twice real time)
MIN_FACTOR, MAX_FACTOR = 0.01, 100.0
#: lateness [s] beyond which the machine is said not to keep the pace (once per run)
WARN_LATE_S = 0.1
HIST_BINS = 480
_LO_S, _HI_S = 1e-6, 100.0


class Pacer:
    """Master observer pacing steps to wall clock at ``factor`` × real time; ``status()`` is its report."""

    status_key = "realtime"      # the run's status.json holds ``status()`` under this key

    def __init__(self, factor: float = 1.0, warn=None, clock=time.perf_counter, sleep=time.sleep):
        factor = float(factor)
        if not (MIN_FACTOR <= factor <= MAX_FACTOR):
            raise ValueError(f"--realtime must be within [{MIN_FACTOR:g}, {MAX_FACTOR:g}], got {factor!r}")
        self.factor = factor
        self.warn = warn
        self._clock, self._sleep = clock, sleep
        self._wall0 = self._sim0 = None
        self._period_s = None
        self.steps = 0
        self.missed = 0
        self.max_late_s = 0.0
        self.warned = False
        self.sim_s = 0.0            # simulated time paced [s] (sum over sessions)
        self.wall_s = 0.0           # wall time of the paced stretches [s]
        self._session_wall0 = self._session_sim0 = None
        self._last_wall = self._last_sim = None
        self._hist = np.zeros(HIST_BINS + 1, dtype=np.int64)   # bin 0: on time (≤ 1 µs late)
        self._scale = HIST_BINS / math.log(_HI_S / _LO_S)

    def _close_session(self) -> None:
        if self._session_wall0 is not None and self._last_wall is not None:
            self.wall_s += self._last_wall - self._session_wall0
            self.sim_s += self._last_sim - self._session_sim0
        self._session_wall0 = None

    def on_start(self, master) -> None:
        self._close_session()
        now = self._clock()
        sim = master.time_offset_s + master.time_s
        self._period_s = master.step_s / self.factor
        if self._wall0 is None:
            self._wall0, self._sim0 = now, sim
        else:   # a later session: its set-up is not simulated time
            self._wall0, self._sim0 = max(now, self._wall0 + (sim - self._sim0) / self.factor), sim
        self._session_wall0, self._session_sim0 = self._wall0, sim
        self._last_wall, self._last_sim = self._wall0, sim

    def on_step(self, master) -> None:
        sim = master.time_offset_s + master.time_s
        deadline = self._wall0 + (sim - self._sim0) / self.factor
        now = self._clock()
        if now < deadline:
            self._sleep(deadline - now)
            now = self._clock()
        late = now - deadline
        self.steps += 1
        if late > _LO_S:
            self._hist[min(HIST_BINS, 1 + int(math.log(late / _LO_S) * self._scale))] += 1
            if late > self.max_late_s:
                self.max_late_s = late
            if late > self._period_s:
                self.missed += 1
                if late > WARN_LATE_S and not self.warned:
                    self.warned = True
                    if self.warn is not None:
                        self.warn(f"warning: the machine cannot keep the pace of {self.factor:g}× real time: "
                                  f"{late * 1e3:.0f} ms behind at t = {sim:.3f} s simulated")
        else:
            self._hist[0] += 1
        self._last_wall, self._last_sim = now, sim

    def on_end(self, master, status: str) -> None:
        self._close_session()

    def _quantile_s(self, q: float) -> float:
        n = int(self._hist.sum())
        if not n:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self._hist), q * n, side="left"))
        if k == 0:
            return 0.0
        upper = _LO_S * math.exp(k / self._scale)           # the bin's upper edge: a bound, never an underestimate
        return min(upper, self.max_late_s)

    def status(self) -> dict:
        """The pace report (``status.json`` key ``realtime``): factor, steps, simulated and wall time of the
        paced stretches [s], lateness p50/p99/max [ms], missed deadlines, and whether the pace was kept."""
        self._close_session()
        return {"factor": self.factor, "steps": self.steps, "sim_s": self.sim_s, "wall_s": self.wall_s,
                "wall_over_sim": (self.wall_s / self.sim_s) if self.sim_s > 0 else None,
                "lateness_p50_ms": self._quantile_s(0.5) * 1e3, "lateness_p99_ms": self._quantile_s(0.99) * 1e3,
                "lateness_max_ms": self.max_late_s * 1e3, "missed_deadlines": self.missed,
                "kept_pace": not self.warned}
