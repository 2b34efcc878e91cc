"""The real FMUs, built with pythonfmu, run through fmpy against the model core."""
import math
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from twin.core import hydraulics as hy
from twin.core.geometry import PITCH, ROLL, PlantParams
from twin.core.kinematics import compensated_inverse_mm, linear_fit, linear_inverse_mm
from twin.core.plant import cylinder_force_N, pose_rad

from conftest import load_slave


def init(slave, params=None, vr=None):
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    for k, v in (params or {}).items():
        if isinstance(v, int):
            slave.setInteger([vr[k]], [v])
        else:
            slave.setReal([vr[k]], [v])
    slave.exitInitializationMode()


@pytest.mark.parametrize("name", ["SwingTable", "Compensator", "HydraulicCylinder"])
def test_fmu_validates_with_units_descriptions_experiment(fmus, name):
    assert validate_fmu(str(fmus[name])) == []
    md = read_model_description(str(fmus[name]))
    assert md.defaultExperiment is not None and float(md.defaultExperiment.stepSize) == pytest.approx(0.001)
    assert md.coSimulation.canGetAndSetFMUstate
    for v in md.modelVariables:
        assert v.description, v.name
        if v.type == "Real" and v.name.endswith(("_mm", "_rad", "_N", "_Pa", "_kg")):
            assert v.unit, v.name
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    assert {u.variable.name for u in md.initialUnknowns} == {v.name for v in outputs}
    with zipfile.ZipFile(fmus[name]) as z:
        names = z.namelist()
    # carries the numpy-only model core, not scipy-dependent modules
    core = f"resources/hltst_core_{name.lower()}"
    assert f"{core}/plant.py" in names and f"{core}/identify.py" not in names


def test_slave_module_names_unique(fmus):
    mods = []
    for name in ("SwingTable", "Compensator", "HydraulicCylinder"):
        with zipfile.ZipFile(fmus[name]) as z:
            mods.append(z.read("resources/slavemodule.txt").decode().strip())
    assert len(set(mods)) == 3


def test_fmus_load_one_after_another_in_one_process(fmus, tmp_path):
    """fmpy's simulate_fmu extracts, runs and deletes each FMU; the next one must still import its own modules."""
    from fmpy import simulate_fmu

    for name in ("SwingTable", "Compensator", "HydraulicCylinder", "SwingTable"):
        res = simulate_fmu(str(fmus[name]), stop_time=0.05, output_interval=0.01)
        assert len(res) >= 5
    res = simulate_fmu(str(fmus["HydraulicCylinder"]), stop_time=0.3, start_values={"length_cmd_mm": 185.0})
    assert res["length_mm"][-1] == pytest.approx(185.0, abs=0.02)


def test_builds_are_reproducible(fmus, tmp_path):
    from twin.fmu.build import build_all

    again = build_all(tmp_path)
    for name in ("SwingTable", "Compensator", "HydraulicCylinder", "HLTST"):
        assert again[name].read_bytes() == fmus[name].read_bytes(), name


def test_cylinder_fmu_matches_core(fmus):
    s, vr, _ = load_slave(fmus["HydraulicCylinder"], "cyl")
    init(s)
    p = hy.CylinderParams()
    st = hy.initial_state(p, 0.0)
    for k in range(300):
        cmd = 190.0 if k < 150 else 170.0
        s.setReal([vr["length_cmd_mm"], vr["load_N"]], [cmd, 500.0])
        s.doStep(k * 1e-3, 1e-3)
        st = hy.advance(p, st, cmd, 500.0, 1e-3)
    got = s.getReal([vr["length_mm"], vr["p_a_Pa"], vr["velocity_mm_s"]])
    assert got == [hy.length_mm(p, st), st.p_a_Pa, st.v_m_s * 1e3]
    s.terminate()
    s.freeInstance()


def test_table_fmu_matches_core(fmus):
    s, vr, _ = load_slave(fmus["SwingTable"], "table")
    init(s, {"incl_noise_deg": 0.0, "delta_roll_side2_mm": -0.4}, vr)
    lens = [195.0, 195.2, 140.0, 139.9]
    s.setReal([vr[f"len_{l}_side{i}_mm"] for l in ("pitch", "roll") for i in (1, 2)] + [vr["payload_kg"]],
              lens + [2500.0])
    s.doStep(0.0, 1e-3)
    p = PlantParams(delta_roll_side2_mm=-0.4, incl_noise_deg=0.0)
    pitch, roll = pose_rad(*lens, p, 2500.0)
    got = s.getReal([vr["pitch_rad"], vr["roll_rad"], vr["pitch_measured_rad"], vr["force_pitch_side2_N"]])
    assert got[0] == pytest.approx(pitch, abs=1e-15) and got[1] == pytest.approx(roll, abs=1e-15)
    assert abs(math.degrees(got[2] - pitch)) <= 0.0005 + 1e-12  # quantised to 0.001 deg
    assert got[3] == pytest.approx(cylinder_force_N(pitch, lens[1], 2500.0, PITCH))
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_compensator_fmu_modes_match_core(fmus, mode):
    s, vr, _ = load_slave(fmus["Compensator"], f"comp{mode}")
    init(s, {"mode": mode, "delta_r4_mm": -0.25, "delta_r5_mm": -0.65, "offset_stroke4_mm": 0.1}, vr)
    x4, y5 = math.radians(3.0), math.radians(-2.0)
    s.setReal([vr["target_pitch_rad"], vr["target_roll_rad"]], [x4, y5])
    s.doStep(0.0, 1e-3)
    got = s.getReal([vr["cmd_pitch_side1_mm"], vr["cmd_roll_side2_mm"]])
    if mode == 0:
        exp = (linear_inverse_mm(x4, linear_fit(PITCH), PITCH), linear_inverse_mm(y5, linear_fit(ROLL), ROLL))
    elif mode == 1:
        exp = compensated_inverse_mm(x4, y5, 0.0, 0.0)
    else:
        exp = compensated_inverse_mm(x4, y5, -0.25, -0.65)
        if mode == 3:
            exp = (exp[0] + 0.1, exp[1])
    assert got == pytest.approx(list(exp), abs=1e-12)
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("name, inputs", [
    ("HydraulicCylinder", {"length_cmd_mm": 195.0, "load_N": 700.0}),
    ("SwingTable", {"len_pitch_side1_mm": 190.0, "len_pitch_side2_mm": 190.0}),
])
def test_state_restore_reproduces_exactly(fmus, name, inputs):
    s, vr, _ = load_slave(fmus[name], f"st-{name}")
    init(s)
    keys = [vr[k] for k in inputs]
    outs = [v.valueReference for v in read_model_description(str(fmus[name])).modelVariables
            if v.causality == "output"]
    t = 0.0
    for _ in range(40):
        s.setReal(keys, list(inputs.values()))
        s.doStep(t, 1e-3)
        t += 1e-3
    state = s.getFMUstate()
    run = []
    for k in range(60):
        s.setReal(keys, list(inputs.values()))
        s.doStep(t + k * 1e-3, 1e-3)
        run.append(s.getReal(outs))
    s.setFMUstate(state)
    again = []
    for k in range(60):
        s.setReal(keys, list(inputs.values()))
        s.doStep(t + k * 1e-3, 1e-3)
        again.append(s.getReal(outs))
    assert run == again  # includes the cylinder's hidden state and the inclinometer noise generator
    s.freeFMUstate(state)
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("name, param, value, needle", [
    ("HydraulicCylinder", "bore_mm", -63.0, "bore_mm must be > 0"),
    ("HydraulicCylinder", "length_min_mm", 250.0, "length_min_mm"),
    ("SwingTable", "pitch_r_mm", -280.0, "positive"),
    ("Compensator", "mode", 9, "mode must be one of"),
])
def test_bad_parameter_is_an_fmi_error_with_message(fmus, name, param, value, needle):
    s, vr, messages = load_slave(fmus[name], f"bad-{name}")
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    if isinstance(value, int):
        s.setInteger([vr[param]], [value])
    else:
        s.setReal([vr[param]], [value])
    with pytest.raises(Exception) as exc:
        s.exitInitializationMode()
    assert "failed with status" in str(exc.value)
    assert any(status == 3 and needle in msg for status, msg in messages), messages  # logged as fmi2Error


def test_nan_input_refused_host_survives(fmus):
    s, vr, messages = load_slave(fmus["HydraulicCylinder"], "nan")
    init(s)
    s.setReal([vr["length_cmd_mm"]], [float("nan")])
    with pytest.raises(Exception):
        s.doStep(0.0, 1e-3)
    assert any("non-finite input" in m for _, m in messages)


def _step_metrics(load_N):
    p = hy.CylinderParams()
    st = hy.initial_state(p, load_N)
    target = p.length_start_mm + 10.0
    lengths = []
    for _ in range(600):
        st = hy.advance(p, st, target, load_N, 1e-3)
        lengths.append(hy.length_mm(p, st))
    lengths = np.array(lengths)
    outside = np.flatnonzero(np.abs(lengths - target) > 0.2)  # 2 % band of the 10 mm step
    settle = (outside[-1] + 1) * 1e-3 if outside.size else 0.0
    overshoot = (lengths.max() - target) / 10.0 * 100
    return settle, overshoot, abs(lengths[-1] - target)


def test_cylinder_step_response_with_and_without_rated_table_load():
    # the load a cylinder of the pitch layer carries at +5 deg with 2.5 t on the table
    load = cylinder_force_N(math.radians(5.0), PITCH.s_max_mm, 2500.0, PITCH)
    assert 500.0 < load < 2000.0
    for f in (0.0, load, -load):
        settle, overshoot, sse = _step_metrics(f)
        assert settle < 0.15, (f, settle)
        assert overshoot < 10.0, (f, overshoot)
        assert sse < 0.01, (f, sse)  # displacement-sensor quantum


def test_cylinder_end_stop_holds():
    p = hy.CylinderParams()
    st = hy.initial_state(p, 0.0)
    for _ in range(1500):
        st = hy.advance(p, st, p.length_max_mm + 20.0, 0.0, 1e-3)
    assert hy.length_mm(p, st) == pytest.approx(p.length_max_mm)
    assert st.v_m_s == 0.0
