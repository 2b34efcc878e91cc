"""Table description files (issue 22): the default table is the paper's, a second table of another size runs
through analyze, identify, commands and a campaign, and every bad table file is refused with FILE:LINE: key."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, run_twin
from twin.cli import main
from twin.core.geometry import PAPER_TABLE, LayerGeometry, PlantParams
from twin.core.plant import pose_rad
from twin.runner.inputs.table_file import load_table

PAPER = ROOT / "tables" / "paper.toml"


def twin(capsys, *args, code=0):
    """The twin CLI in this process (fast: no interpreter start); returns (stdout, stderr)."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert rc == code, (rc, out[-2000:], err[-2000:])
    return out, err
LARGE = ROOT / "tables" / "large_8t.toml"

#: Table 1 of the paper as printed (inputs, not outputs of the code).
TABLE1 = {"pitch": dict(r_mm=280.0, m_mm=320.0, s_m_mm=180.0, s_max_mm=204.3, s_min_mm=155.6, l_mm=210.0),
          "roll": dict(r_mm=280.0, m_mm=330.0, s_m_mm=155.0, s_max_mm=179.4, s_min_mm=130.8, l_mm=220.0)}


def test_the_shipped_paper_table_is_table_1_and_the_default():
    t = load_table(PAPER)
    assert t == PAPER_TABLE
    assert (t.rated_payload_kg, t.angle_limit_deg) == (2500.0, 5.0)
    for layer, values in TABLE1.items():
        g = t.layers[layer]
        for k, v in values.items():
            assert getattr(g, k) == v
        assert (g.end_stop_min_mm, g.end_stop_max_mm) == (values["s_min_mm"] - 0.5, values["s_max_mm"] + 0.5)
    assert t.plant_params() == PlantParams()


@pytest.mark.slow
def test_default_and_explicit_paper_table_give_the_same_bytes(tmp_path):
    """A reduced campaign on the default table and on --table tables/paper.toml: the same messages and numbers
    (scripts/compare_runs.py compared the full campaign with the code before tables existed)."""
    sets = ["--set", "experiment.step_deg=5", "--set", "experiment.runs=3", "--set",
            'experiment.controllers=["linear"]', "--set", "experiment.payloads_kg=[0.0]"]
    runs = {}
    for name, extra in (("default", []), ("explicit", ["--table", PAPER])):
        res = json.loads(run_twin("campaign", "--out", tmp_path / name, "--json", *sets, *extra,
                                  check_code=0).stdout)
        runs[name] = Path(res["run_dir"])
    from mcap.reader import make_reader

    def messages(d):
        with open(next(d.glob("*.mcap")), "rb") as fh:
            return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages(log_time_order=False)]

    a, b = messages(runs["default"]), messages(runs["explicit"])
    assert len(a) > 1000 and a == b
    ra, rb = (json.loads((runs[k] / "report.json").read_text()) for k in ("default", "explicit"))
    assert ra == rb and ra["scenario"]["table"]["name"] == "paper"


# -- the second table ---------------------------------------------------------------------------------------
def _theta_m(r, m, s_m):
    return math.acos((r * r + m * m - s_m * s_m) / (2 * r * m))   # law of cosines


def test_analyze_on_the_large_table(tmp_path, capsys):
    res = json.loads(twin(capsys, "analyze", "--table", LARGE, "--out", tmp_path, "--json", "--mc-tables", 20,
                          "--stroke-step", 2)[0])
    text = LARGE.read_text()
    import tomllib

    spec = tomllib.loads(text)
    for layer in ("pitch", "roll"):
        g = spec[layer]
        th = _theta_m(g["r_mm"], g["m_mm"], g["s_m_mm"])
        assert res[layer]["theta_m_rad"] == pytest.approx(th, rel=1e-12)
        s = np.linspace(g["s_min_mm"], g["s_max_mm"], 1001)
        x = np.degrees(np.arccos((g["r_mm"] ** 2 + g["m_mm"] ** 2 - s**2) / (2 * g["r_mm"] * g["m_mm"])) - th)
        slope, intercept = np.polyfit(s, x, 1)
        lf = res[layer]["linear_fit"]
        assert lf["slope_deg_per_mm"] == pytest.approx(slope, rel=1e-9)
        assert lf["intercept_deg"] == pytest.approx(intercept, rel=1e-9)
        assert res[layer]["grid"]["excluded_stroke_mm"] == g["s_m_mm"]
    assert res["table"]["name"] == "large_8t"


def _synthetic_rows(table, truth, noise_deg, seed, path):
    """Identification rows of a plant of ``table``'s geometry (contour errors ``truth``: δ41, δ42, δ51, δ52):
    strokes from the nominal inverse of the protocol targets, angles from the pose of those strokes plus noise."""
    from twin.core.kinematics import inverse_mm

    rng = np.random.default_rng(seed)
    plant = table.plant_params(delta_pitch_side1_mm=truth[0], delta_pitch_side2_mm=truth[1],
                               delta_roll_side1_mm=truth[2], delta_roll_side2_mm=truth[3])
    rows = []
    for layer in ("pitch", "roll"):
        for k, a in enumerate(np.linspace(-table.angle_limit_deg, table.angle_limit_deg, 21)):
            tp, tr = (math.radians(a), 0.0) if layer == "pitch" else (0.0, math.radians(a))
            s4, s5 = inverse_mm(tp, table.pitch), inverse_mm(tr, table.roll)
            p, r = pose_rad(s4, s4, s5, s5, plant, 0.0, table.pitch, table.roll)
            p += math.radians(rng.normal(0, noise_deg))
            r += math.radians(rng.normal(0, noise_deg))
            rows.append([layer, k + 1, tp, tr, p, r, s4 if layer == "pitch" else s5])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["layer", "step", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad",
                    "stroke_mm"])
        w.writerows([[r[0], r[1], *(repr(float(v)) for v in r[2:])] for r in rows])
    return plant


def test_identify_synthetic_data_of_the_large_table(tmp_path, capsys):
    table = load_table(LARGE)
    truth = (0.0, -0.4, 0.0, -0.9)
    data = tmp_path / "rows.csv"
    _synthetic_rows(table, truth, 0.002, 3, data)
    out = tmp_path / "ident"
    res = json.loads(twin(capsys, "identify", data, "--table", LARGE, "--mean-radius", "--json", "--out", out)[0])
    fit = res["mean_radius"]
    for i, dr in enumerate((truth[1] - truth[0], truth[3] - truth[2])):
        assert abs(fit["beta"][i] - dr) <= 3 * fit["std_err_mm"][i], (fit["beta"], fit["std_err_mm"])
    assert res["L_mm"] == {"L4": table.pitch.L_mm, "L5": table.roll.L_mm}
    # the paper's table refuses these rows (strokes of another mechanism) ...
    err = twin(capsys, "identify", data, code=2)[1]
    assert "outside the pitch cylinder's range" in err
    # ... and a fit made for the large table is refused on another table, naming both
    doc = out / "identification.json"
    assert json.loads(doc.read_text())["table"]["name"] == "large_8t"
    for cmd in (("commands", "--pitch", 1, "--roll", 1), ("shadow", tmp_path / "none.csv")):
        err = twin(capsys, *cmd, "--identified", doc, code=2)[1]
        assert "large_8t" in err and "'paper'" in err, err
    twin(capsys, "commands", "--pitch", 1, "--roll", 1, "--identified", doc, "--table", LARGE)


def test_commands_put_a_plant_of_the_large_table_on_target(capsys):
    table = load_table(LARGE)
    dr4, dr5 = -0.35, -0.8
    res = json.loads(twin(capsys, "commands", "--table", LARGE, "--design", 13, "--delta-r4", dr4, "--delta-r5", dr5,
                          "--json")[0])
    assert res["refused"] == 0 and len(res["targets"]) == 13
    # the plant: side 1 the datum (δ1 = 0, δ2 = Δr), the large table's geometry, no load
    g = {k: table.layers[k] for k in ("pitch", "roll")}
    geoms = [LayerGeometry(k, **{f: getattr(g[k], f) for f in ("r_mm", "m_mm", "s_m_mm", "s_max_mm", "s_min_mm",
                                                                "l_mm", "L_mm")}) for k in ("pitch", "roll")]
    plant = PlantParams(0.0, dr4, 0.0, dr5, L4_mm=g["pitch"].L_mm, L5_mm=g["roll"].L_mm)
    worst = 0.0
    for row in res["targets"]:
        p, r = pose_rad(row["len_pitch_side1_mm"], row["len_pitch_side2_mm"], row["len_roll_side1_mm"],
                        row["len_roll_side2_mm"], plant, 0.0, *geoms)
        worst = max(worst, abs(math.degrees(p) - row["target_pitch_deg"]), abs(math.degrees(r) - row["target_roll_deg"]))
    assert worst <= 0.01
    # at +5° the large table's pitch stroke is beyond the paper table's end stop; the paper's table refuses it
    out = twin(capsys, "commands", "--pitch", 5, "--roll", 0, "--table", LARGE, "--delta-r4", 0, "--delta-r5", 0,
               "--json")[0]
    assert json.loads(out)["targets"][0]["len_pitch_side1_mm"] > PAPER_TABLE.pitch.end_stop_max_mm
    paper = json.loads(twin(capsys, "commands", "--pitch", 5, "--roll", 0, "--json")[0])["targets"][0]
    assert paper["status"] == "ok" and paper["len_pitch_side1_mm"] <= PAPER_TABLE.pitch.end_stop_max_mm


@pytest.mark.slow
def test_a_reduced_campaign_on_the_large_table_identifies_the_plant_truth(tmp_path, capsys):
    scen = tmp_path / "large.toml"
    scen.write_text(f'name = "large"\nkind = "campaign"\ntable = "{LARGE}"\n'
                    "[plant]\ndelta_pitch_side2_mm = -0.4\ndelta_roll_side2_mm = -0.9\n"
                    "[experiment]\nstep_deg = 2.5\nruns = 3\ncontrollers = [\"linear\", \"compensated\"]\n")
    res = json.loads(run_twin("campaign", scen, "--out", tmp_path, "--json", check_code=0).stdout)
    report = json.loads((Path(res["run_dir"]) / "report.json").read_text())
    assert report["scenario"]["table"]["name"] == "large_8t"
    assert report["scenario"]["experiment"]["payloads_kg"] == [0.0, 8000.0]   # the table's rated payload
    assert all(report["truth_within_ci95"]), report["identified"]
    assert report["identified"]["delta_r4_mm"] == pytest.approx(-0.4, abs=0.02)
    assert report["identified"]["delta_r5_mm"] == pytest.approx(-0.9, abs=0.02)
    red = {(r["payload_kg"], r["axis"]): r for r in report["reductions"] if r["controller"] == "compensated"}
    assert all(r["mean_abs_error_reduction_percent"] > 80 for r in red.values()), red
    # the log carries the table: audit rebuilds the fit on its geometry, identify of the log uses it
    log = next(Path(res["run_dir"]).glob("*.mcap"))
    audit = json.loads(twin(capsys, "audit", log, "--json")[0])
    assert audit["ok"], audit
    from mcap.reader import make_reader
    from twin.runner.inputs.table_file import table_from_parameters

    with open(log, "rb") as fh:
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    assert table_from_parameters(meta["parameters"]) == load_table(LARGE) and meta["run"]["table"] == "large_8t"
    ident = twin(capsys, "identify", log, "--json")[0]
    assert json.loads(ident)["table"]["name"] == "large_8t"
    err = twin(capsys, "identify", log, "--table", PAPER, code=2)[1]
    assert "'large_8t'" in err and "'paper'" in err


def test_shadow_records_are_checked_against_the_table(tmp_path, capsys):
    """A record of the large table (its strokes beyond the paper's end stops): refused on the paper's table,
    shadowed on its own with residuals at the noise-free prediction of its geometry."""
    from twin.core.kinematics import inverse_mm

    table = load_table(LARGE)
    rows = []
    for k in range(40):   # 4 s at 10 Hz: level, then +3° pitch and −2° roll
        tp, tr = (0.0, 0.0) if k < 20 else (math.radians(3.0), math.radians(-2.0))
        s4, s5 = inverse_mm(tp, table.pitch), inverse_mm(tr, table.roll)
        exact = table.plant_params(delta_pitch_side2_mm=0.0, delta_roll_side2_mm=0.0)   # the model: Δr = 0
        p, r = pose_rad(s4, s4, s5, s5, exact, 0.0, table.pitch, table.roll)
        rows.append([0.1 * k, s4, s4, s5, s5, 0.0, math.degrees(p), math.degrees(r)])
    rec = tmp_path / "record.csv"
    rec.write_text("time_s,len_pitch_side1_mm,len_pitch_side2_mm,len_roll_side1_mm,len_roll_side2_mm,payload_kg,"
                   "pitch_measured_deg,roll_measured_deg\n" + "\n".join(",".join(repr(float(v)) for v in r)
                                                                    for r in rows) + "\n")
    err = twin(capsys, "shadow", rec, "--no-log", code=2)[1]
    assert "len_pitch_side1_mm" in err and "outside the mechanism" in err
    res = json.loads(twin(capsys, "shadow", rec, "--no-log", "--json", "--table", LARGE)[0])
    assert res["table"] == "large_8t"
    assert res["residual"]["pitch"]["max_abs_deg"] < 1e-6 and res["residual"]["roll"]["max_abs_deg"] < 1e-6, res


def test_fmu_parameters_follow_the_table(tmp_path, capsys):
    """HLTST.ssp's parameter set (``twin fmu build --table``) and a session's parameters come from the table."""
    from twin.fmu.ssp import CYLINDERS, parameter_bindings, ssd_xml

    table = load_table(LARGE)
    b = parameter_bindings(table=table)
    for layer in ("pitch", "roll"):
        g = table.layers[layer]
        for inst in ("table", "compensator"):
            assert b[inst][f"{layer}_r_mm"] == g.r_mm and b[inst][f"{layer}_l_mm"] == g.l_mm
        assert (b["compensator"][f"{layer}_end_stop_min_mm"], b["compensator"][f"{layer}_end_stop_max_mm"]) == \
            (g.end_stop_min_mm, g.end_stop_max_mm)
    assert (b["table"]["L4_mm"], b["table"]["L5_mm"]) == (table.pitch.L_mm, table.roll.L_mm)
    assert b["table"]["pulleys_per_side"] == 4 and b["compensator"]["bore_mm"] == 80.0
    for inst, (layer, _side) in CYLINDERS.items():
        g = table.layers[layer]
        assert (b[inst]["length_min_mm"], b[inst]["length_max_mm"], b[inst]["length_start_mm"]) == \
            (g.end_stop_min_mm, g.end_stop_max_mm, g.s_m_mm)
        assert b[inst]["bore_mm"] == 80.0 and b[inst]["moving_mass_kg"] == 484.0
    xml = ssd_xml(b).decode()
    assert '<ssv:Parameter name="pitch_end_stop_max_mm">' in xml and "329.7" in xml
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD["no triangle"][0])
    err = twin(capsys, "fmu", "build", "--table", bad, "--out", tmp_path / "fmu", code=2)[1]
    assert "roll.s_max_mm" in err and not (tmp_path / "fmu").exists()


def test_sizing_rule(tmp_path):
    """Without a bore the paper's cylinder is kept while it holds twice the design load, else scaled in area."""
    from twin.core.plant import cylinder_capacity_N, rated_cylinder_load_N

    text = BASE.split("[cylinders]")[0]   # no [cylinders], [pulleys], [inclinometer]
    f = tmp_path / "t.toml"
    f.write_text(text)
    assert load_table(f).cylinder == PAPER_TABLE.cylinder
    f.write_text(_variant(text, "rated_payload_kg = 2500.0", "rated_payload_kg = 200000.0"))
    big = load_table(f)
    load = rated_cylinder_load_N(big.pitch, big.roll, 2e5, big.angle_limit_rad)
    assert load == pytest.approx(80 * rated_cylinder_load_N(PAPER_TABLE.pitch, PAPER_TABLE.roll, 2500.0,
                                                             PAPER_TABLE.angle_limit_rad), rel=1e-9)   # linear in M
    c, p = big.cylinder, PAPER_TABLE.cylinder
    assert cylinder_capacity_N(c) >= 2 * load > cylinder_capacity_N(p)
    k = c.area_a_m2 / p.area_a_m2
    assert c.bore_mm == float(int(c.bore_mm)) and c.rod_mm / c.bore_mm == pytest.approx(p.rod_mm / p.bore_mm)
    for key in ("valve_rated_flow_L_min", "dead_volume_L", "moving_mass_kg", "coulomb_friction_N"):
        assert getattr(c, key) == pytest.approx(k * getattr(p, key))
    # a given bore that cannot hold the load is refused
    f.write_text(_variant(BASE, "rated_payload_kg = 2500.0", "rated_payload_kg = 200000.0"))
    from twin.runner.inputs.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"t.toml:\d+: cylinders.bore_mm: a 63 mm bore"):
        load_table(f)


def test_sweep_runs_on_the_given_table():
    from twin.runner.sweep.sweep import load_sweep, make_tasks

    sweep = load_sweep(ROOT / "scenarios" / "sweep_tolerance.toml", 1, str(LARGE))
    tasks = make_tasks(sweep)
    assert tasks and all(t["table"] == str(LARGE.resolve()) for t in tasks)
    plain = make_tasks(load_sweep(ROOT / "scenarios" / "sweep_tolerance.toml", 1))
    assert {t["task_id"] for t in plain}.isdisjoint(t["task_id"] for t in tasks)


def test_working_range_and_rated_load_follow_the_table(capsys):
    from twin.runner.experiments.campaign import design_targets_deg
    from twin.runner.inputs.scenario import ScenarioError, load_scenario

    odd = ROOT / "tests" / "data" / "table_odd_4deg.toml"
    table = load_table(odd)
    sc = load_scenario(ROOT / "scenarios" / "campaign.toml", table=table)
    assert sc.experiment["max_deg"] == 4.0 and sc.experiment["payloads_kg"] == [0.0, 1200.0]
    assert (sc.plant["L4_mm"], sc.plant["L5_mm"]) == (100.0, 180.0)
    pts = design_targets_deg(13, table)[0]
    assert np.max(np.abs(pts)) <= 4.0 and np.max(np.abs(pts)) > 3.5
    with pytest.raises(ScenarioError, match=r"experiment.max_deg: must be within \(0, 4\] deg"):
        load_scenario(ROOT / "scenarios" / "campaign.toml", ["experiment.max_deg=5.0"], table)
    with pytest.raises(ScenarioError, match=r"load.payload_kg: must be within \[0, 2400\] kg"):
        load_scenario(ROOT / "scenarios" / "identification.toml", ["load.payload_kg=2500.0"], table)
    out = json.loads(twin(capsys, "commands", "--table", odd, "--pitch", 4.5, "--roll", 0, "--json")[0])
    assert out["targets"][0]["status"] == "refused" and "beyond ±4 deg" in out["targets"][0]["reason"]


# -- bad table files ----------------------------------------------------------------------------------------
def _variant(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


BASE = PAPER.read_text()
#: case -> (file text, key named, words of the message, text of the line named: None = no line)
BAD = {
    "unknown key": (_variant(BASE, "l_mm = 210.0", "l_mm = 210.0\nwidth_mm = 3.0"), "pitch.width_mm", "unknown key",
                    "width_mm = 3.0"),
    "unknown section": (BASE + "\n[frame]\nmass_kg = 1\n", "frame", "unknown section", "[frame]"),
    "missing key": (_variant(BASE, "m_mm = 330.0\n", ""), "roll.m_mm", "missing value", "[roll]"),
    "missing top key": (_variant(BASE, "rated_payload_kg = 2500.0\n", ""), "rated_payload_kg", "missing value",
                        None),
    "non-finite": (_variant(BASE, "r_mm = 280.0", "r_mm = nan"), "pitch.r_mm", "finite", "r_mm = nan"),
    "non-positive": (_variant(BASE, "l_mm = 220.0", "l_mm = -220.0"), "roll.l_mm", "must be within",
                     "l_mm = -220.0"),
    "not a number": (_variant(BASE, "L_mm = 132.4", 'L_mm = "wide"'), "pitch.L_mm", "must be a number",
                     'L_mm = "wide"'),
    "s_m outside": (_variant(BASE, "s_m_mm = 180.0", "s_m_mm = 210.0"), "pitch.s_m_mm",
                    "s_min_mm < s_m_mm < s_max_mm", "s_m_mm = 210.0"),
    "no triangle": (_variant(BASE, "s_max_mm = 179.4", "s_max_mm = 700.0"), "roll.s_max_mm", "triangle",
                    "s_max_mm = 700.0"),
    "end stop inside": (_variant(BASE, "L_mm = 250.9", "L_mm = 250.9\nend_stop_max_mm = 170.0"),
                        "roll.end_stop_max_mm", "inside the working range", "end_stop_max_mm = 170.0"),
    "end stop no triangle": (_variant(BASE, "L_mm = 250.9", "L_mm = 250.9\nend_stop_max_mm = 700.0"),
                             "roll.end_stop_max_mm", "not reachable by a triangle", "end_stop_max_mm = 700.0"),
    "angle": (_variant(BASE, "angle_limit_deg = 5.0", "angle_limit_deg = 0"), "angle_limit_deg", "must be within",
              "angle_limit_deg = 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_table_files_exit_2_with_file_line_key(case, tmp_path, capsys):
    text, key, words, anchor = BAD[case]
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    line = None if anchor is None else next(i for i, raw in enumerate(text.splitlines(), 1) if raw.strip() == anchor)
    where = f"{bad}:{line}: {key}: " if line else f"{bad}: {key}: "
    for cmd in (("analyze", "--out", tmp_path / "a", "--mc-tables", 1), ("commands", "--pitch", 1, "--roll", 1)):
        err = twin(capsys, *cmd, "--table", bad, code=2)[1]
        assert where in err and words in err, (case, err)
        assert not (tmp_path / "a").exists()   # refused before any work


def test_a_scenario_names_its_table_relative_to_itself(tmp_path, capsys):
    (tmp_path / "t").mkdir()
    bad = tmp_path / "t" / "bad.toml"
    bad.write_text(BAD["end stop inside"][0])
    scen = tmp_path / "s.toml"
    scen.write_text('name = "x"\nkind = "identification"\ntable = "t/bad.toml"\n')
    err = twin(capsys, "run", scen, "--out", tmp_path / "out", code=2)[1]
    assert f"{bad}:" in err and "roll.end_stop_max_mm" in err
    scen.write_text('name = "x"\nkind = "identification"\ntable = "t/none.toml"\n')
    err = twin(capsys, "run", scen, "--out", tmp_path / "out", code=2)[1]
    assert f"{scen}:3: table:" in err
    assert not (tmp_path / "out").exists()


def test_rows_beyond_table_1_inside_the_stated_end_stops(tmp_path, paper_csv, capsys):
    """A table whose roll cylinder reaches 181 mm: identification rows at 180.03 mm are poses of it."""
    table = tmp_path / "mine.toml"
    table.write_text(_variant(_variant(BASE, 'name = "paper"', 'name = "mine"'), "L_mm = 250.9",
                              "L_mm = 250.9\nend_stop_max_mm = 181.0"))
    rows = list(csv.reader(paper_csv.read_text().splitlines()))
    i = next(k for k, r in enumerate(rows) if r[0] == "roll" and float(r[6]) > 179.0)
    rows[i][6] = "180.03"
    data = tmp_path / "rows.csv"
    data.write_text("\n".join(",".join(r) for r in rows) + "\n")
    err = twin(capsys, "identify", data, code=2)[1]
    assert f"row {i + 1}, column stroke_mm: 180.03 mm is outside the roll cylinder's range [130.3, 179.9] mm" in err
    res = json.loads(twin(capsys, "identify", data, "--table", table, "--json")[0])
    assert res["table"]["name"] == "mine" and res["table"]["roll"]["end_stop_max_mm"] == 181.0


def test_a_sweep_draws_the_tables_rated_payload_unless_it_states_one(tmp_path):
    from twin.runner.inputs.scenario import ScenarioError
    from twin.runner.sweep.sweep import load_sweep, make_tasks

    base = (ROOT / "scenarios" / "campaign.toml").resolve()
    f = tmp_path / "s.toml"
    f.write_text(f'name = "s"\nbase = "{base}"\nsamples = 2\n[[classes]]\nname = "a"\ntolerance_mm = 0.01\n')
    rated = load_table(LARGE).rated_payload_kg
    assert {t["payload_kg"] for t in make_tasks(load_sweep(f, None, str(LARGE)))} == {rated}
    assert {t["payload_kg"] for t in make_tasks(load_sweep(f, None))} == {2500.0}
    f.write_text(f.read_text() + f"[draw]\npayload_kg = [1000.0, {2 * rated + 1}]\n")
    with pytest.raises(ScenarioError, match=r"draw.payload_kg: must be at most 2x the rated"):
        load_sweep(f, None, str(LARGE))
