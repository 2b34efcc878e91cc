"""Beyond the paper: the load-aware controller (Compensator mode 4) and the compliance identification."""
import json
import math

import numpy as np
import pytest

from twin.core.geometry import PITCH, ROLL, PlantParams
from twin.core.identify import IdentificationData, fit
from twin.core.kinematics import load_aware_inverse_mm
from twin.core.plant import cylinder_force_N, payload_from_forces_kg

from conftest import load_slave, run_twin
from test_fmus import init


def test_payload_from_forces_recovers_mass():
    angles = [0.05, 0.05, -0.03, -0.03]
    lengths = [195.0, 195.0, 145.0, 145.0]
    geoms = [PITCH, PITCH, ROLL, ROLL]
    forces = [cylinder_force_N(a, s, 1800.0, g) for a, s, g in zip(angles, lengths, geoms)]
    m, den = payload_from_forces_kg(forces, angles, lengths, geoms)
    assert m == pytest.approx(1800.0) and den > 0
    assert payload_from_forces_kg([0.0] * 4, [0.0] * 4, lengths, geoms)[1] == 0.0  # level: not observable


def test_compensator_mode4_estimates_payload_from_pressures(fmus):
    s, vr, _ = load_slave(fmus["Compensator"], "la")
    c = 2.45e-4
    init(s, {"mode": 4, "delta_r4_mm": -0.25, "delta_r5_mm": -0.65, "mean_delta4_mm": -0.12,
             "mean_delta5_mm": -0.32, "compliance_mm_per_kg": c}, vr)
    x4, y5, payload = math.radians(3.0), math.radians(-2.0), 2000.0
    s.setReal([vr["target_pitch_rad"], vr["target_roll_rad"]], [x4, y5])
    s.doStep(0.0, 1e-3)
    cmds = s.getReal([vr["cmd_pitch_side1_mm"], vr["cmd_roll_side1_mm"]])
    aa, ab = math.pi / 4 * 0.063**2, math.pi / 4 * (0.063**2 - 0.036**2)
    pb = 5e6
    for layer, side, angle, length, geom in (("pitch", 1, x4, cmds[0], PITCH), ("pitch", 2, x4, cmds[0], PITCH),
                                             ("roll", 1, y5, cmds[1], ROLL), ("roll", 2, y5, cmds[1], ROLL)):
        f = cylinder_force_N(angle, length, payload, geom)
        s.setReal([vr[f"p_a_{layer}_side{side}_Pa"], vr[f"p_b_{layer}_side{side}_Pa"]], [(f + pb * ab) / aa, pb])
    for k in range(1, 3000):
        s.doStep(k * 1e-3, 1e-3)
    est, s4, s5 = s.getReal([vr["payload_estimate_kg"], vr["cmd_pitch_side1_mm"], vr["cmd_roll_side2_mm"]])
    assert est == pytest.approx(payload, rel=2e-3)  # the commands moved a little while it converged
    exp = load_aware_inverse_mm(x4, y5, -0.25, -0.65, -0.12, -0.32, c * est)
    assert (s4, s5) == pytest.approx(exp, abs=1e-9)
    # the load correction is not a rounding error: it moves the commands by ~0.05 mm
    no_load = load_aware_inverse_mm(x4, y5, -0.25, -0.65, -0.12, -0.32, 0.0)
    assert abs(s4 - no_load[0]) > 0.01
    # moving cylinders: the estimate holds
    s.setReal([vr["velocity_pitch_side1_mm_s"]], [3.0])
    s.setReal([vr["p_a_pitch_side1_Pa"]], [1e7])
    s.doStep(3.0, 1e-3)
    assert s.getReal([vr["payload_estimate_kg"]])[0] == pytest.approx(est)


def test_compliance_identified_from_two_payloads():
    p = PlantParams()
    rng = np.random.default_rng(2)
    deg = np.radians([0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0, -1, -2, -3, -4, -5, -4, -3, -2, -1, 0.0])
    rows = []
    c_true = 9.80665 / (2 * 2 * p.contact_stiffness_N_per_mm)
    for payload in (0.0, 2500.0):
        for layer in ("pitch", "roll"):
            for a in deg:
                x4, y5 = (a, 0.0) if layer == "pitch" else (0.0, a)
                s4, s5 = load_aware_inverse_mm(x4, y5, -0.25, -0.65, -0.125, -0.325, c_true * payload, check=False)
                rows.append((layer, x4, y5, (s4 if layer == "pitch" else s5) + rng.normal(0, 0.003), payload))
    layer, x4, y5, s, pl = zip(*rows)
    d = IdentificationData(np.array(layer), np.array(x4), np.array(y5), np.array(x4), np.array(y5), np.array(s),
                           np.array(pl))
    res = fit(d, model="load")
    assert abs(res.beta[4] - c_true) < 3 * res.std_err[4]
    assert abs(res.beta[0] + 0.25) < 3 * res.std_err[0]


@pytest.fixture(scope="module")
def default_campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    proc = run_twin("campaign", "--out", out, "--json", "--no-log", check_code=0)   # the report is what is read
    res = json.loads(proc.stdout)
    return json.loads((out / res["run_id"] / "report.json").read_text())


@pytest.mark.slow
def test_load_aware_holds_at_rated_load_on_the_default_campaign(default_campaign):
    ratio = {(d["controller"], d["axis"]): d["rated_over_no_load_mean_abs_error"]
             for d in default_campaign["load_sensitivity"]}
    for axis in ("pitch", "roll"):
        assert ratio[("load_aware", axis)] <= 1.2
        assert ratio[("compensated", axis)] > 3.0  # the paper's method is clearly worse at rated load
    assert any(v["controller"] == "load_aware" for v in default_campaign["validation"])
    lm = default_campaign["identified_load_model"]
    c_true = 9.80665 / (2 * 2 * 1.0e4)
    assert abs(lm["beta"][4] - c_true) < 3 * lm["std_err_mm"][4]
