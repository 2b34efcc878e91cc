"""The twin beside a real table (issue 16): `twin commands` against the real Compensator FMU, `twin validate` on a
campaign's own validation rows, `twin shadow` on records the twin made with a known plant truth.

Records: two identification runs of the twin (2.5° steps, 17 settled poses each, exported at 100 Hz with
`twin shadow --export-record`), the second on a plant whose Δr4 is 0.05 mm larger (δ42 −0.25 → −0.20 mm) and
with another noise seed; the drift record is the two concatenated in time (the table stopped level, its pitch
groove changed, the recording went on: `concat_records`)."""
import csv
import json
import math

import numpy as np
import pytest

from conftest import load_slave, run_twin

WINDOW = 8            # twin shadow's default --window
STATED_DELAY = 4      # README: a 0.05 mm step is detected at the 4th settled pose after the change


# -- twin commands ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def identified_json(tmp_path_factory):
    """identification.json written by `twin identify --out` (plain, extended, mean-radius and load fits) from
    rows the core plant makes at 0 and 2500 kg (δ41 = 0.05 mm so that δ̄ ≠ Δr/2)."""
    from twin.core.geometry import PITCH, ROLL, PlantParams
    from twin.core.kinematics import inverse_mm
    from twin.core.plant import pose_rad

    out = tmp_path_factory.mktemp("ident")
    plant = PlantParams(delta_pitch_side1_mm=0.05, delta_pitch_side2_mm=-0.2, delta_roll_side2_mm=-0.6)
    rng = np.random.default_rng(3)
    rows = []
    for payload in (0.0, 2500.0):
        for layer in ("pitch", "roll"):
            for a in np.arange(-5.0, 5.01, 1.0):
                p, r = (a, 0.0) if layer == "pitch" else (0.0, a)
                s4, s5 = inverse_mm(math.radians(p), PITCH), inverse_mm(math.radians(r), ROLL)
                x, y = pose_rad(s4, s4, s5, s5, plant, payload)
                x, y = x + rng.normal(0, 1e-5), y + rng.normal(0, 1e-5)
                rows.append([layer, len(rows) + 1, math.radians(p), math.radians(r), x, y,
                             s4 if layer == "pitch" else s5, payload])
    data = out / "rows.csv"
    with open(data, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["layer", "step", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad",
                    "stroke_mm", "payload_kg"])
        w.writerows(rows)
    run_twin("identify", data, "--extended", "--mean-radius", "--load", "--out", out, check_code=0)
    return out / "identification.json"


def _compensator_commands(fmu, params: dict, targets_deg, payload_kg: float) -> np.ndarray:
    """The real Compensator FMU (fmpy): the four commands for each target."""
    s, vr, _ = load_slave(fmu, "compensator")
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setInteger([vr["mode"]], [params.pop("mode")])
    for k, v in params.items():
        s.setReal([vr[k]], [float(v)])
    s.setReal([vr["payload_prior_kg"]], [payload_kg])
    s.exitInitializationMode()
    moving = [vr[f"velocity_{l}_side{i}_mm_s"] for l in ("pitch", "roll") for i in (1, 2)]
    s.setReal(moving, [1.0] * 4)      # cylinders moving: the load-aware payload estimate holds its prior
    out, t = [], 0.0
    cmds = [vr[f"cmd_{l}_side{i}_mm"] for l in ("pitch", "roll") for i in (1, 2)]
    for p, r in targets_deg:
        s.setReal([vr["target_pitch_rad"], vr["target_roll_rad"]], [math.radians(p), math.radians(r)])
        s.doStep(t, 0.001)
        t += 0.001
        out.append(s.getReal(cmds))
    s.terminate()
    s.freeInstance()
    return np.array(out)


@pytest.mark.parametrize("mode", ["linear", "nominal", "compensated", "extended", "load_aware"])
def test_commands_agree_with_the_compensator_fmu(mode, identified_json, tmp_path):
    from twin.core.control import CONTROLLERS
    from twin.runner.session.twin_system import ensure_fmus

    doc = json.loads(identified_json.read_text())
    payload = 1800.0
    targets = tmp_path / "targets.csv"
    grid = [(p, r) for p in (-4.5, -2.0, 0.0, 0.3, 3.0, 4.6) for r in (-4.6, -1.0, 0.0, 2.5, 4.5)]
    targets.write_text("pitch_deg,roll_deg\n" + "".join(f"{p},{r}\n" for p, r in grid))
    res = json.loads(run_twin("commands", "--targets", targets, "--identified", identified_json, "--mode", mode,
                              "--payload", payload, "--json", check_code=0).stdout)
    ok = [t for t in res["targets"] if t["status"] == "ok"]
    assert len(ok) >= len(grid) - 3, res["targets"]
    # the FMU's parameters straight from the file (the load fit is the richest one in it)
    b = dict(zip(doc["load"]["parameters"], doc["load"]["beta"]))
    params = {"mode": CONTROLLERS[mode], "L4_mm": doc["L_mm"]["L4"], "L5_mm": doc["L_mm"]["L5"],
              "delta_r4_mm": b["delta_r4_mm"], "delta_r5_mm": b["delta_r5_mm"],
              "mean_delta4_mm": b["mean_delta4_mm"], "mean_delta5_mm": b["mean_delta5_mm"],
              "compliance_mm_per_kg": b["compliance_mm_per_kg"]}
    if mode == "extended":
        e = doc["extended"]["beta"]
        params.update(delta_r4_mm=e[0], delta_r5_mm=e[1], offset_stroke4_mm=e[2], offset_stroke5_mm=e[3])
    fmu = _compensator_commands(ensure_fmus()["Compensator"], params,
                                [(t["target_pitch_deg"], t["target_roll_deg"]) for t in ok], payload)
    ours = np.array([[t[c] for c in ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm",
                                     "len_roll_side2_mm")] for t in ok])
    assert np.max(np.abs(ours - fmu)) <= 1e-9
    for t in res["targets"]:
        if t["status"] != "ok":
            assert "beyond" in t["reason"] and t["len_pitch_side1_mm"] is None


def test_commands_predicted_pose_and_refusals(tmp_path):
    out = tmp_path / "sp.csv"
    run_twin("commands", "--design", 13, "--delta-r4", -0.25, "--delta-r5", -0.65, "--csv", out, check_code=0)
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 13 and all(r["status"] == "ok" for r in rows)
    for r in rows:   # compensated commands on the table the model describes land on the target
        assert float(r["predicted_pitch_deg"]) == pytest.approx(float(r["target_pitch_deg"]), abs=2e-4)
        assert float(r["predicted_roll_deg"]) == pytest.approx(float(r["target_roll_deg"]), abs=2e-4)
    res = json.loads(run_twin("commands", "--pitch", 2, "--roll", 5, "--delta-r4", -0.25, "--delta-r5", -0.65,
                              "--json", check_code=0).stdout)
    assert res["refused"] == 1 and "roll compensated command 179.9389 mm" in res["targets"][0]["reason"]
    res = json.loads(run_twin("commands", "--pitch", 6, "--roll", 0, "--json", check_code=0).stdout)
    assert "beyond ±5 deg" in res["targets"][0]["reason"]
    bad = tmp_path / "bad.csv"
    bad.write_text("pitch_deg,roll_deg\n1,2\n1,x\n")
    p = run_twin("commands", "--targets", bad, check_code=2)
    assert f"{bad}:3: roll_deg: 'x' is not a number" in p.stderr
    p = run_twin("commands", "--pitch", 1, check_code=2)
    assert "--pitch and --roll" in p.stderr
    p = run_twin("commands", "--design", 5, "--pitch", 1, "--roll", 1, check_code=2)
    assert "exactly one of" in p.stderr


# -- twin validate ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_campaign(reduced_campaign, tmp_path_factory):
    """The session's reduced campaign (conftest.reduced_campaign: three controllers at 0 and 2500 kg) and its
    validation rows written as a real table's measured poses."""
    res, out = reduced_campaign
    run_dir = out / res["run_id"]
    measured = tmp_path_factory.mktemp("measured") / "measured.csv"
    with open(run_dir / "validation.csv") as fh, open(measured, "w", newline="") as fo:
        w = csv.writer(fo)
        w.writerow(["controller", "payload_kg", "target_pitch_deg", "target_roll_deg", "measured_pitch_deg",
                    "measured_roll_deg"])
        for r in csv.DictReader(fh):
            w.writerow([r["controller"], r["payload_kg"]] + [repr(math.degrees(float(r[k]))) for k in (
                "target_pitch_rad", "target_roll_rad", "pitch_measured_rad", "roll_measured_rad")])
    return json.loads((run_dir / "report.json").read_text()), measured


def _close(a, b):
    """Equal as JSON values: text, flags and None exactly, numbers within 1e-9 relative, lists and tables item
    by item (pytest.approx takes numbers only since pytest 9.2)."""
    if a is None or b is None or isinstance(b, (str, bool)) or isinstance(a, (str, bool)):
        return type(a) is type(b) and a == b
    if isinstance(b, dict):
        return isinstance(a, dict) and a.keys() == b.keys() and all(_close(a[k], b[k]) for k in b)
    if isinstance(b, list):
        return isinstance(a, list) and len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    return isinstance(a, (int, float)) and a == pytest.approx(b, rel=1e-9, abs=1e-12)


def test_validate_reproduces_the_campaign_report(small_campaign, tmp_path):
    report, measured = small_campaign
    res = json.loads(run_twin("validate", measured, "--json", "--out", tmp_path, "--bootstrap", 500, "--seed", 1,
                              check_code=0).stdout)
    assert len(res["validation"]) == len(report["validation"]) == 12     # 3 controllers × 2 payloads × 2 axes
    for ours, theirs in zip(res["validation"], report["validation"]):
        assert (ours["payload_kg"], ours["controller"], ours["axis"]) == \
            (theirs["payload_kg"], theirs["controller"], theirs["axis"])
        for k, v in theirs.items():
            assert _close(ours[k], v), (k, ours[k], v)
        ci = ours["ci95"]["mean_abs_error_percent"]
        assert ci[0] <= ours["mean_abs_error_percent"] <= ci[1]
    assert len(res["reductions"]) == len(report["reductions"]) == 8      # 2 controllers against linear, × 2 × 2
    for ours, theirs in zip(res["reductions"], report["reductions"]):
        for k, v in theirs.items():
            assert _close(ours[k], v), (k, ours[k], v)
        ci = ours["ci95"]["mean_abs_error_reduction_percent"]
        assert ci[0] <= ours["mean_abs_error_reduction_percent"] <= ci[1] and ci[1] - ci[0] > 0
    for ours, theirs in zip(res["load_sensitivity"], report["load_sensitivity"]):
        assert _close(ours["rated_over_no_load_mean_abs_error"], theirs["rated_over_no_load_mean_abs_error"])
    assert res["bootstrap"]["paired_payloads_kg"] == [0.0, 2500.0]
    for f in ("validation.json", "errors_pitch_0kg.png", "errors_roll_2500kg.png", "summary_rmse_rad.png"):
        assert (tmp_path / f).stat().st_size > 0
    again = json.loads(run_twin("validate", measured, "--json", "--bootstrap", 500, "--seed", 1,
                                check_code=0).stdout)
    assert again["reductions"][0]["ci95"] == res["reductions"][0]["ci95"]


def test_validate_bad_input(tmp_path):
    f = tmp_path / "m.csv"
    f.write_text("controller,payload_kg,target_pitch_deg,target_roll_deg,measured_pitch_deg\nlinear,0,1,1,1\n")
    assert "missing column(s) measured_roll_deg" in run_twin("validate", f, check_code=2).stderr
    f.write_text("controller,payload_kg,target_pitch_deg,target_roll_deg,measured_pitch_deg,measured_roll_deg\n"
                 "linear,0,1,1,1,1\nlinear,0,1,1,nan,1\n")
    assert f"{f}:3: measured_pitch_deg: 'nan' is not a finite number" in run_twin("validate", f, check_code=2).stderr


# -- twin shadow --------------------------------------------------------------------------------------------
def _read_csv(path):
    with open(path) as fh:
        r = csv.reader(fh)
        header = next(r)
        return header, np.array([[float(v) for v in row] for row in r])


def concat_records(first, second, out):
    """``second`` appended to ``first`` in time, one sample interval after its end."""
    h, a = _read_csv(first)
    _, b = _read_csv(second)
    dt = a[1, 0] - a[0, 0]
    b[:, 0] += a[-1, 0] + dt
    with open(out, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(h)
        w.writerows([[repr(float(v)) for v in row] for row in np.vstack([a, b])])
    return len(a)


@pytest.fixture(scope="module")
def records(identification_pair, tmp_path_factory):
    """The two identification runs of ``identification_pair`` exported at 100 Hz (``twin shadow --export-record``)
    and concatenated in time (``ab.csv``), with the first run's identification."""
    d = tmp_path_factory.mktemp("records")
    logs = identification_pair["logs"]
    for name in ("a", "b"):
        run_twin("shadow", "--export-record", logs[name], d / f"{name}.csv", "--rate", 100, check_code=0)
    n_a = concat_records(d / "a.csv", d / "b.csv", d / "ab.csv")
    return {"dir": d, "logs": logs, "ident": identification_pair["ident"], "n_a": n_a}


def _shadow(*args):
    return json.loads(run_twin("shadow", *args, "--json", "--no-log", check_code=0).stdout)


def test_export_record_has_the_documented_columns(records):
    header, a = _read_csv(records["dir"] / "a.csv")
    assert header == ["time_s", "len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm",
                      "payload_kg", "pitch_measured_deg", "roll_measured_deg"]
    assert np.allclose(np.diff(a[:, 0]), 0.01) and a[:, 1].max() > 200.0 and a[:, 4].min() < 132.0


def test_shadow_without_drift(records, tmp_path):
    res = run_twin("shadow", records["dir"] / "a.csv", "--identified", records["ident"], "--out", tmp_path,
                   "--json", check_code=0)
    r = json.loads(res.stdout)
    assert r["samples"] == records["n_a"] and r["poses"] == 17 and r["drift_events"] == []
    noise = math.sqrt(0.005**2 + 0.001**2 / 12)          # the inclinometer: σ 0.005°, quantum 0.001°
    for ax in ("pitch", "roll"):
        assert 0.9 * noise < r["residual"][ax]["rmse_deg"] < 1.1 * noise, r["residual"]
        assert abs(r["residual"][ax]["bias_deg"]) < 0.001
    assert len(r["estimates"]) == 17 - WINDOW + 1
    for e in r["estimates"]:
        assert abs(e["delta_r4_mm"] + 0.25) < 3 * e["delta_r4_se_mm"] + 0.001
        assert abs(e["delta_r5_mm"] + 0.65) < 3 * e["delta_r5_se_mm"] + 0.001
    # the overlay: a verified MCAP log and a Rerun recording with measured and predicted under /shadow
    run_twin("verify", tmp_path / "shadow.mcap", check_code=0)
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(tmp_path / "shadow.rrd").stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for ax in ("pitch", "roll"):
        for kind in ("measured", "predicted", "residual"):
            assert rows[f"/shadow/{ax}/{kind}_deg"] == r["samples"]
    from twin.log.reader import read_log

    ch = read_log(tmp_path / "shadow.mcap").fmu("shadow")
    _, a = _read_csv(records["dir"] / "a.csv")
    assert np.array_equal(ch.columns["pitch_measured_deg"], a[:, 6])
    assert np.allclose(ch.times_s, a[:, 0], atol=1e-9)
    assert json.loads((tmp_path / "shadow.json").read_text())["drift_events"] == []


def test_shadow_mcap_record_gives_the_same_result(records, tmp_path):
    mc = tmp_path / "a.mcap"
    run_twin("shadow", "--export-record", records["logs"]["a"], mc, "--rate", 100, check_code=0)
    a = _shadow(records["dir"] / "a.csv", "--identified", records["ident"])
    b = _shadow(mc, "--identified", records["ident"])
    assert (a["samples"], a["poses"]) == (b["samples"], b["poses"])
    assert a["residual"] == b["residual"] and a["estimates"] == b["estimates"]


def test_shadow_detects_a_change_of_delta_r4(records):
    r = _shadow(records["dir"] / "ab.csv", "--identified", records["ident"])
    t_change = records["n_a"] * 0.01
    poses = r["pose_list"]
    first_new = next(p["pose"] for p in poses if p["t_start_s"] >= t_change - 1e-9)
    assert r["poses"] == 34 and len(r["drift_events"]) == 1, r["drift_events"]
    ev = r["drift_events"][0]
    assert ev["parameter"] == "delta_r4_mm" and ev["time_s"] > t_change
    assert abs(ev["from_mm"] + 0.25) < 0.002 and ev["to_mm"] > ev["from_mm"] + 0.02
    delay = ev["pose"] - first_new + 1         # the n-th settled pose after the change
    assert 1 <= delay <= STATED_DELAY <= WINDOW, (ev, first_new)
    last = r["estimates"][-1]                  # a window of the changed table only
    assert last["first_pose"] >= first_new
    assert abs(last["delta_r4_mm"] - (-0.20)) < 3 * last["delta_r4_se_mm"], last
    assert abs(last["delta_r5_mm"] - (-0.65)) < 3 * last["delta_r5_se_mm"], last
    # the roll residual shows the change: the coupling of 0.05 mm over L4 = 132.4 mm is 0.0216°
    late = [b for b in r["residual_blocks"] if b["t_start_s"] >= t_change + 1.0]
    assert all(0.015 < b["roll"]["bias_deg"] < 0.028 for b in late), late
    # without an identification the table as first recorded is the reference: the same single event
    r0 = _shadow(records["dir"] / "ab.csv")
    assert r0["reference"]["source"] == "first window" and abs(r0["reference"]["delta_r4_mm"] + 0.25) < 0.003
    assert [(e["parameter"], e["pose"]) for e in r0["drift_events"]] == [("delta_r4_mm", ev["pose"])]


def test_shadow_bad_input(records, tmp_path):
    header, a = _read_csv(records["dir"] / "a.csv")

    def write(rows, cols=header):
        f = tmp_path / "rec.csv"
        with open(f, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            w.writerows(rows)
        return f

    from twin.runner.inputs.data import DataError
    from twin.runner.field.shadow import read_record

    def refused(rows, cols=header):
        with pytest.raises(DataError) as exc:
            read_record(write(rows, cols))
        return str(exc.value)

    rows = [[repr(float(v)) for v in row] for row in a[:50]]
    f = tmp_path / "rec.csv"
    assert "missing column(s) roll_measured_deg" in refused([row[:-1] for row in rows], header[:-1])
    bad = [list(r) for r in rows]
    bad[10][0] = bad[8][0]
    assert f"{f}:12: time_s: 0.08 s does not increase" in refused(bad)
    bad = [list(r) for r in rows]
    bad[20][6] = "nan"
    p = run_twin("shadow", write(bad), check_code=2)        # through the CLI: exit 2, no traceback
    assert f"{f}:22: pitch_measured_deg: nan is not a finite number" in p.stderr and "Traceback" not in p.stderr
    bad = [list(r) for r in rows]
    bad[30][3] = "120.0"
    assert f"{f}:32: len_roll_side1_mm: 120.0000 mm is outside the mechanism" in refused(bad)
    assert "below 10 Hz" in refused([list(r) for r in rows[::20]])
    assert f"{f}:22: time_s: interval 0.02 s differs" in refused([list(r) for r in rows[:20] + rows[21:]])
    bad = [list(r) for r in rows]
    bad[5][5] = "-3"
    assert f"{f}:7: payload_kg: -3.0 is negative" in refused(bad)
    assert "no such file" in run_twin("shadow", tmp_path / "none.csv", check_code=2).stderr
    with pytest.raises(DataError, match="export it first"):
        read_record(records["logs"]["a"])
    p = run_twin("shadow", f, "--window", 1, check_code=2)
    assert "twin: error: --window must be >= 2" in p.stderr and "Traceback" not in p.stderr


def test_validate_uneven_data_and_missing_baseline(tmp_path):
    """Controllers not measured at every payload, no linear baseline: numbers for what is there, a note, figures
    of the complete ones, no traceback."""
    f = tmp_path / "m.csv"
    lines = ["controller,payload_kg,target_pitch_deg,target_roll_deg,measured_pitch_deg,measured_roll_deg"]
    for payload in (0, 2500):
        for c in (("compensated", "mine") if payload == 0 else ("compensated",)):
            for p, r in ((2, -3), (-4, 1), (0.2, 4)):
                lines.append(f"{c},{payload},{p},{r},{p * 1.01},{r * 0.99}")
    f.write_text("\n".join(lines) + "\n")
    res = json.loads(run_twin("validate", f, "--json", "--out", tmp_path / "o", "--bootstrap", 200,
                              check_code=0).stdout)
    assert len(res["validation"]) == 6 and res["reductions"] == [] and "no controller named 'linear'" in res["note"]
    assert "mine" in res["note"] and [q["controller"] for q in res["load_sensitivity"]] == ["compensated"] * 2
    m = next(x for x in res["validation"] if x["controller"] == "mine" and x["axis"] == "pitch")
    assert m["mean_abs_error_percent"] == pytest.approx(1.0) and m["n_percent_points"] == 2
    assert (tmp_path / "o" / "errors_pitch_2500kg.png").exists()
    res = json.loads(run_twin("validate", f, "--json", "--baseline", "mine", "--bootstrap", 0, check_code=0).stdout)
    assert len(res["reductions"]) == 2 and "ci95" not in res["reductions"][0]
