"""A table holding its pose: the cylinders and the table skip recomputing a bitwise fixed point of their inputs.

The skip must be exact. A run where every step recomputes everything is made by restoring the FMU state before
each step (a restore drops what the slaves remember), and must give the same values bit for bit.
"""
import gc
import math

import numpy as np
import pytest

from twin.core.geometry import PlantParams
from twin.runner.inputs.scenario import SCHEMA
from twin.core.control import Controller
from twin.runner.session.twin_system import TwinSession, ensure_fmus


def _session():
    run = {k: f.default for k, f in SCHEMA["run"].items()}
    s = TwinSession(ensure_fmus()["HLTST"], PlantParams(seed=5), Controller("compensated", -0.25, -0.65), 2500.0, run)
    s.master.set_input("compensator", "target_pitch_rad", math.radians(1.5))
    s.master.set_input("compensator", "target_roll_rad", math.radians(-2.0))
    return s


def _slaves(class_name):
    return [o for o in gc.get_objects() if type(o).__name__ == class_name and hasattr(o, "_state")]


@pytest.mark.slow
def test_holding_skips_the_fixed_point_and_changes_no_bit():
    steps = 6000           # the move settles within ~1.5 s; bitwise rest comes at ~3.8 s; then a hold at rest
    a = _session()
    try:
        rows_a = []
        for _ in range(steps):
            a.master.step()
            rows_a.append(a.master.values.copy())
        resting = [c for c in _slaves("HydraulicCylinder") if c._rest is not None]
        assert len(resting) == 4, "the four cylinders should have reached a bitwise fixed point"
    finally:
        a.close()
    b = _session()
    try:
        m = b.master
        rows_b = []
        for _ in range(steps):
            snap = m.save_state()
            m.restore_state(snap)      # drops the remembered fixed points: this step recomputes everything
            m.free_state(snap)
            m.step()
            rows_b.append(m.values.copy())
    finally:
        b.close()
    va, vb = np.array(rows_a), np.array(rows_b)
    assert va.view(np.uint64).tobytes() == vb.view(np.uint64).tobytes()
    # and the hold really reached rest well before the end: after the last change of anything but the noisy
    # inclinometer readings, the skips ran for hundreds of steps
    names = [f"{inst}.{var}" for inst, (_, variables) in a.master.layout.items() for var in variables]
    quiet = [i for i, n in enumerate(names) if n not in ("table.pitch_measured_rad", "table.roll_measured_rad")]
    moved = np.flatnonzero(np.any(np.diff(va[:, quiet], axis=0) != 0, axis=1))
    assert moved.size and moved[-1] < steps - 300, moved[-5:]
