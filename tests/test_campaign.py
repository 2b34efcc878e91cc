"""Short campaigns on the real FMUs through the real CLI."""
import json
import signal
import subprocess
import sys
import time

import pytest

from conftest import REDUCED_CAMPAIGN, ROOT, run_twin


@pytest.fixture(scope="module")
def campaign(reduced_campaign):
    """The session's reduced campaign (conftest.reduced_campaign; also read by test_ts_reader, test_beside_table)."""
    return reduced_campaign


def test_campaign_report_contract(campaign):
    res, out = campaign
    run_dir = out / res["run_id"]
    report = json.loads((run_dir / "report.json").read_text())
    assert {"delta_r4_mm", "delta_r5_mm", "std_err_mm"} <= set(report["identified"])
    assert set(report["truth"]) >= {"delta_r4_mm", "delta_r5_mm"}
    v = report["validation"]
    assert {(m["payload_kg"], m["controller"], m["axis"]) for m in v} == {
        (p, c, a) for p in (0.0, 2500.0) for c in ("linear", "compensated", "load_aware") for a in ("pitch", "roll")}
    for m in v:
        assert {"mean_error_percent", "mean_abs_error_percent", "max_abs_error_percent", "rmse_rad"} <= set(m)
    for r in report["reductions"]:
        assert {"payload_kg", "axis", "mean_abs_error_reduction_percent", "rmse_reduction_percent"} <= set(r)
    assert report["design"]["runs"] == 5 and len(report["design"]["points_deg"]) == 5
    assert report["scenario"]["experiment"]["runs"] == 5
    for f in ("report.md", "identification.csv", "identification_rated_load.csv", "validation.csv", "identification_residuals.png", "design.png",
              "errors_pitch_2500kg.png", "analysis/heatmap_independent_pitch.png"):
        assert (run_dir / f).exists(), f


def test_campaign_identifies_the_plant_truth(campaign):
    res, _ = campaign
    assert res["truth_within_ci95"] == [True, True]
    assert res["identified"]["delta_r4_mm"] == pytest.approx(-0.25, abs=0.01)


def test_compensation_helps_much_at_no_load_less_at_rated_load(campaign):
    res, _ = campaign
    red = {(r["payload_kg"], r["axis"]): r["mean_abs_error_reduction_percent"] for r in res["reductions"]}
    for axis in ("pitch", "roll"):
        assert red[(0.0, axis)] >= 80.0
        assert 0.0 < red[(2500.0, axis)] < red[(0.0, axis)]
    comp = [m for m in res["validation"] if m["controller"] == "compensated" and m["payload_kg"] == 2500.0]
    assert all(m["max_abs_error_percent"] <= 5.0 for m in comp)


def test_identification_recovers_other_plant_truths(tmp_path):
    proc = run_twin("run", ROOT / "scenarios" / "identification.toml", "--out", tmp_path, "--json",
                    "--set", "experiment.step_deg=2.5", "--set", "plant.delta_pitch_side1_mm=0.1",
                    "--set", "plant.delta_pitch_side2_mm=-0.3", "--set", "plant.delta_roll_side2_mm=0.4",
                    "--set", "run.seed=5", check_code=0)
    res = json.loads(proc.stdout)
    ident, truth = res["identified"], res["truth"]
    assert truth["delta_r4_mm"] == pytest.approx(-0.4) and truth["delta_r5_mm"] == pytest.approx(0.4)
    for i, key in enumerate(("delta_r4_mm", "delta_r5_mm")):
        lo, hi = ident["ci95_mm"][i]
        assert lo <= truth[key] <= hi, (key, ident[key], lo, hi)


def test_trajectory_demo(tmp_path):
    proc = run_twin("run", ROOT / "scenarios" / "trajectory_demo.toml", "--out", tmp_path, "--json", check_code=0)
    res = json.loads(proc.stdout)
    pts = res["points"]
    assert len(pts) == 5 and pts[-1]["time_s"] < 30.0
    for p in pts:
        assert p["pitch_deg"] == pytest.approx(p["target_pitch_deg"], abs=0.03)
        assert p["roll_deg"] == pytest.approx(p["target_roll_deg"], abs=0.03)


def test_ctrl_c_stops_cleanly_and_keeps_results(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "campaign", "--out", str(tmp_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob("*/scenario.json")):
        time.sleep(0.2)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    run_dir = next(tmp_path.iterdir())
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["sim_time_s"] > 0
    assert "interrupted" in err


def test_unreachable_compensated_target_is_refused_after_identification(tmp_path):
    proc = run_twin("campaign", "--out", tmp_path, "--json", *REDUCED_CAMPAIGN, "--set", "plant.delta_pitch_side2_mm=-3.0",
                    "--set", 'experiment.controllers=["linear", "compensated"]')
    assert proc.returncode == 1
    res = json.loads(proc.stdout)
    assert res["status"] == "failed" and "beyond the stroke range" in res["error"] and "compensated" in res["error"]
    from twin.log.verify import verify

    log = tmp_path / res["run_id"] / f"{res['run_id']}.mcap"
    assert all(c.ok for c in verify(log))


def test_campaign_log_is_complete_over_all_sessions(campaign):
    from twin.log.verify import verify

    res, out = campaign
    log = out / res["run_id"] / f"{res['run_id']}.mcap"
    checks = verify(log)
    assert all(c.ok for c in checks), checks
    counts = next(c for c in checks if c.name == "counts")
    assert "7 per-step channels" in counts.detail
