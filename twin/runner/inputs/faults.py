"""Fault injection: the kinds of a scenario's ``[[faults]]`` entries and how each reaches the FMUs.

A scenario's ``[[faults]]`` entries (time_s, instance, kind, value) are applied through the FMUs'
fault-injection inputs when the run's time reaches ``time_s``:

| kind | instance | effect (value) |
|---|---|---|
| ``incl_stuck`` | table | inclinometer readings freeze at their last values |
| ``incl_dropout`` | table | inclinometer readings become NaN |
| ``sensor_drift`` | cylinder | the displacement sensor drifts at ``value`` mm/s (default 0.5) |
| ``supply_loss`` | cylinder | only ``value`` of the supply pressure is left (default 0.1) |
| ``leakage`` | cylinder | internal leakage of ``value`` m³/(s·Pa) across the piston (default 5e-11) |
| ``end_stop`` | cylinder | ``value`` mm is added to its command (default 60): it runs into an end stop |
| ``fmu_error`` | any | the FMU fails at its next doStep (fmi2Discard with a message) |

Reactions (as a position controller would): a layer whose two cylinders differ by more than
``run.pair_divergence_mm`` stops its move and holds (the targets freeze at the measured pose), a dropped-out
inclinometer ends the move, an FMU error terminates every instance; each is an ``/events`` error and the run
ends with status "fault" or "failed" and exit code 1, its log complete up to that point. The reactions are the
session's (``twin_system.TwinSession``, which raises ``FaultDetected``).
"""
from __future__ import annotations

from dataclasses import dataclass

CYLINDER_INSTANCES = ("cyl_pitch_1", "cyl_pitch_2", "cyl_roll_1", "cyl_roll_2")
INSTANCES = ("compensator", "table", *CYLINDER_INSTANCES)

#: kind -> (allowed instances, FMU input, value when the fault starts (None: the entry's value), default value)
KINDS = {
    "incl_stuck": (("table",), "fault_incl_mode", 1.0, None),
    "incl_dropout": (("table",), "fault_incl_mode", 2.0, None),
    "sensor_drift": (CYLINDER_INSTANCES, "fault_sensor_drift_mm_s", None, 0.5),
    "supply_loss": (CYLINDER_INSTANCES, "fault_supply_scale", None, 0.1),
    "leakage": (CYLINDER_INSTANCES, "fault_leakage_m3_per_s_Pa", None, 5e-11),
    "end_stop": (CYLINDER_INSTANCES, "fault_cmd_offset_mm", None, 60.0),
    "fmu_error": (INSTANCES, "fault_fail", 1.0, None),
}


@dataclass(frozen=True)
class Fault:
    time_s: float
    instance: str
    kind: str
    value: float | None = None

    @property
    def port(self) -> str:
        return KINDS[self.kind][1]

    @property
    def port_value(self) -> float:
        _, _, fixed, default = KINDS[self.kind]
        if fixed is not None:
            return fixed
        return float(self.value if self.value is not None else default)

    def describe(self) -> str:
        v = "" if KINDS[self.kind][2] is not None else f" ({self.port_value:g})"
        return f"{self.kind}{v} at {self.instance}"


def check_fault(entry: dict) -> str | None:
    """Error message for an invalid [[faults]] entry, or None."""
    kind, inst = entry.get("kind"), entry.get("instance")
    if kind not in KINDS:
        return f"unknown fault kind {kind!r}; one of {', '.join(KINDS)}"
    if inst not in KINDS[kind][0]:
        return f"fault {kind} applies to {', '.join(KINDS[kind][0])}, not {inst!r}"
    return None
