"""Our master on the real HLTST.ssp, and the same SSP in libcosimpy and ecospy."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.core.geometry import PITCH, ROLL, PlantParams
from twin.core.kinematics import linear_fit, linear_inverse_mm
from twin.core.plant import pose_rad
from twin.cosim.master import FMIError, Master, SettleDetector
from twin.cosim.ssp import read_ssp

ORDER = ["compensator", "cyl_pitch_1", "cyl_pitch_2", "cyl_roll_1", "cyl_roll_2", "table"]
TARGET = (math.radians(2.0), math.radians(-1.0))


def core_prediction_deg():
    """Where the core says the table ends for TARGET under the SSP's default (linear baseline) controller."""
    s4 = linear_inverse_mm(TARGET[0], linear_fit(PITCH), PITCH)
    s5 = linear_inverse_mm(TARGET[1], linear_fit(ROLL), ROLL)
    return np.degrees(pose_rad(s4, s4, s5, s5, PlantParams(), 0.0))


def run_ours(ssp, stop_s=1.0):
    m = Master(read_ssp(ssp), order=ORDER)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", TARGET[0])
    m.set_input("compensator", "target_roll_rad", TARGET[1])
    m.run(int(round(stop_s / m.step_s)))
    out = (math.degrees(m.get("table", "pitch_rad")), math.degrees(m.get("table", "roll_rad")))
    m.terminate()
    return out


def run_other(which, ssp, tmpdir=None):
    """Run libcosimpy / ecospy in a subprocess (they log to stdout and own threads), with ``TMPDIR`` = ``tmpdir``
    if given."""
    code = f"""
import json, math
from twin.cosim.others import run_{which}
r = run_{which}({str(ssp)!r}, {{("compensator", "target_pitch_rad"): {TARGET[0]!r},
                               ("compensator", "target_roll_rad"): {TARGET[1]!r}}},
                1.0, 0.001, [("table", "pitch_rad"), ("table", "roll_rad")])
print("RESULT" + json.dumps([math.degrees(v) for v in r["values"].values()]))
"""
    env = {**os.environ, "TMPDIR": str(tmpdir)} if tmpdir else None
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")]
    assert line, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(line[0][6:])


def test_six_instances_in_one_process_settle_where_core_predicts(fmus):
    got = run_ours(fmus["HLTST"])
    exp = core_prediction_deg()
    assert got == pytest.approx(tuple(exp), abs=0.01)


@pytest.mark.parametrize("which", ["libcosim", "ecos"])
def test_ssp_in_independent_masters_agrees(fmus, which, tmp_path):
    theirs = run_other(which, fmus["HLTST"], tmp_path)
    assert not list(tmp_path.iterdir())   # nothing left in the temporary folder (Ecos leaves its unpacked SSP)
    ours = run_ours(fmus["HLTST"])
    exp = core_prediction_deg()
    assert theirs == pytest.approx(list(exp), abs=0.01)
    assert theirs == pytest.approx(list(ours), abs=0.01)


def test_rollback_reproduces(fmus):
    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", TARGET[0])
    m.run(30)
    snap = m.save_state()
    m.run(40)
    first = m.values.copy()
    t_first = m.time_s
    m.restore_state(snap)
    assert m.step_index == 30
    m.run(40)
    assert m.time_s == t_first
    np.testing.assert_array_equal(m.values, first)
    m.free_state(snap)
    m.terminate()


def test_the_unpacked_fmus_are_removed_with_or_without_terminate(fmus):
    """terminate removes the master's unpacked FMUs; a master never terminated removes them when it is collected
    or, at the latest, when its process exits (a subprocess that ends without calling terminate)."""
    import gc

    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    folders = [Path(d) for d in m._tmpdirs]
    assert len(folders) == 3 and all(d.is_dir() for d in folders)
    m.terminate()
    assert not any(d.exists() for d in folders)
    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    folders = [Path(d) for d in m._tmpdirs]
    del m
    gc.collect()
    assert not any(d.exists() for d in folders)
    code = ("import sys; from twin.cosim.master import Master; from twin.cosim.ssp import read_ssp; "
            f"m = Master(read_ssp(sys.argv[1]), order={ORDER!r}); m.initialize(); m.run(5); print(*m._tmpdirs)")
    proc = subprocess.run([sys.executable, "-c", code, str(fmus["HLTST"])], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    left = proc.stdout.split()
    assert len(left) == 3 and not any(Path(d).exists() for d in left)


def test_external_inputs_reach_the_fmu_and_roll_back_with_the_state(fmus):
    """The master gathers only connected inputs at each step; an external one is put in place by set_input and
    by restore_state: what the FMU holds (recorded back after the step) is what was set, and after a rollback
    the input set after the snapshot is gone."""
    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", 0.01)
    m.set_input("cyl_roll_2", "fault_cmd_offset_mm", 0.25)
    m.run(3)
    assert m.get("compensator", "target_pitch_rad") == 0.01 and m.get("cyl_roll_2", "fault_cmd_offset_mm") == 0.25
    snap = m.save_state()
    m.set_input("compensator", "target_pitch_rad", 0.02)
    m.set_input("cyl_roll_2", "fault_cmd_offset_mm", -1.0)
    m.run(5)
    assert m.get("compensator", "target_pitch_rad") == 0.02 and m.get("cyl_roll_2", "fault_cmd_offset_mm") == -1.0
    m.restore_state(snap)
    m.run(5)
    assert m.get("compensator", "target_pitch_rad") == 0.01 and m.get("cyl_roll_2", "fault_cmd_offset_mm") == 0.25
    # the connected inputs still follow their sources at every step
    assert m.get("cyl_pitch_1", "length_cmd_mm") == m.get("compensator", "cmd_pitch_side1_mm")
    m.free_state(snap)
    m.terminate()


def test_settle_detector():
    d = SettleDetector([0, 1], threshold=0.1, dwell_steps=3)
    seq = [[1, 0], [0.05, 0.0], [0.0, 0.01], [0.0, 0.2], [0, 0], [0, 0], [0, 0]]
    out = [d.update(np.array(v, float)) for v in seq]
    assert out == [False, False, False, False, False, False, True]


def test_fmu_error_mid_run_is_reported_with_instance_and_time(fmus):
    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    m.initialize()
    m.run(5)
    m.set_input("compensator", "target_pitch_rad", float("nan"))
    with pytest.raises(FMIError) as exc:
        m.step()
    e = exc.value
    assert e.instance == "compensator" and e.function == "fmi2DoStep" and e.time_s == pytest.approx(0.005)
    assert "must be finite" in str(e)
    m.terminate("error")
