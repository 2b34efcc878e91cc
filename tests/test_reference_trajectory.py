"""Speed work must not change results: a fixed run compared with a stored reference trajectory.

Regenerate (only after a deliberate change of the models, saying so in the commit):
    python tests/test_reference_trajectory.py
"""
import json
import math
import sys
from pathlib import Path

import numpy as np

REF = Path(__file__).parent / "data" / "reference_trajectory.json"
SIGNALS = [("table", "pitch_rad"), ("table", "roll_rad"), ("table", "pitch_measured_rad"),
           ("cyl_pitch_1", "length_mm"), ("cyl_roll_2", "length_mm"), ("cyl_pitch_2", "p_a_Pa"),
           ("cyl_roll_1", "velocity_mm_s"), ("table", "force_pitch_side1_N")]


def trajectory():
    from twin.core.geometry import PlantParams
    from twin.runner.inputs.scenario import SCHEMA
    from twin.core.control import Controller
    from twin.runner.session.twin_system import TwinSession, ensure_fmus

    run = {k: f.default for k, f in SCHEMA["run"].items()}
    s = TwinSession(ensure_fmus()["HLTST"], PlantParams(seed=3), Controller("compensated", -0.25, -0.65), 2500.0, run)
    m = s.master
    idx = [m.index(i, v) for i, v in SIGNALS]
    rows = []
    for target in ((2.0, -1.5), (-3.0, 2.0)):
        m.set_input("compensator", "target_pitch_rad", math.radians(target[0]))
        m.set_input("compensator", "target_roll_rad", math.radians(target[1]))
        for k in range(400):
            m.step()
            if k % 10 == 9:
                rows.append([float(m.values[i]) for i in idx])
    s.close()
    return rows


def test_matches_reference():
    ref = json.loads(REF.read_text())
    got = np.array(trajectory())
    want = np.array(ref["rows"])
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    REF.write_text(json.dumps({"signals": SIGNALS, "rows": trajectory()}))
    print(f"wrote {REF}")
