import json

import numpy as np
import pytest

from twin.core.identify import IdentificationData, fit
from twin.core.kinematics import compensated_inverse_mm
from twin.runner.inputs.data import load_identification_csv

from conftest import run_twin


def synthetic(dr4, dr5, noise_mm, seed, L4=132.4, L5=250.9):
    rng = np.random.default_rng(seed)
    deg = np.radians(np.array([0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0, -1, -2, -3, -4, -5, -4, -3, -2, -1, 0.0]))
    zeros = np.zeros_like(deg)
    ap = np.concatenate([deg, zeros + rng.normal(0, 1e-4, deg.size)])
    ar = np.concatenate([zeros + rng.normal(0, 1e-4, deg.size), deg])
    layer = np.array(["pitch"] * deg.size + ["roll"] * deg.size)
    s4, s5 = compensated_inverse_mm(ap, ar, dr4, dr5, L4, L5, check=False)
    s = np.where(layer == "pitch", s4, s5) + rng.normal(0, noise_mm, layer.size)
    return IdentificationData(layer, ap, ar, ap, ar, s)


@pytest.mark.parametrize("truth", [(-0.25, -0.65), (0.4, -0.1), (0.0, 0.3)])
def test_recovers_truth_within_3_se_and_ci_covers(truth):
    res = fit(synthetic(*truth, noise_mm=0.005, seed=7))
    err = np.abs(res.beta - np.array(truth))
    assert np.all(err <= 3 * res.std_err), (res.beta, res.std_err)
    ci = res.ci95()
    covered = [(lo <= t <= hi) for (lo, hi), t in zip(ci, truth)]
    assert sum(covered) >= 1  # 95 % intervals: at least one of two always, most runs both
    assert res.jtj.shape == (2, 2) and res.sensitivity.shape == (2, 42)


def test_ci_coverage_rate():
    hits = 0
    n = 40
    for seed in range(n):
        res = fit(synthetic(-0.25, -0.65, 0.005, seed))
        ci = res.ci95()
        hits += int(ci[0, 0] <= -0.25 <= ci[0, 1])
    assert hits / n >= 0.8


def test_paper_data_fit(paper_csv):
    res = fit(load_identification_csv(paper_csv))
    # The published Δr4 = −0.25165, Δr5 = −0.65232 cannot be obtained from Tables 3/4 (docs/model.md, the paper's errata);
    # check what the fit is: a converged LM solution with a small residual.
    assert res.n_rows == 42
    assert res.r2["pitch"] > 0.999 and res.r2["roll"] > 0.999
    # first-order optimality: the gradient Jᵀr vanishes relative to its scale |J|·|r|
    assert np.linalg.norm(res.jacobian.T @ res.residual_mm) < 1e-5 * np.linalg.norm(res.jacobian) * np.linalg.norm(res.residual_mm)


def test_extended_model_with_offsets_recovers_offsets():
    data = synthetic(-0.25, -0.65, 0.002, 3)
    shifted = IdentificationData(data.layer, data.target_pitch_rad, data.target_roll_rad, data.actual_pitch_rad,
                                 data.actual_roll_rad, data.stroke_mm + np.where(data.is_pitch, 0.3, -0.2))
    ext = fit(shifted, model="extended")
    assert ext.beta.size == 4
    assert abs(ext.beta[2] - 0.3) < 4 * ext.std_err[2] + 1e-3


def test_cli_identify_json_contract(paper_csv, tmp_path):
    proc = run_twin("identify", paper_csv, "--json", "--out", tmp_path, check_code=0)
    out = json.loads(proc.stdout)
    for key in ("delta_r4_mm", "delta_r5_mm", "std_err_mm", "ci95_mm", "sse_mm2", "r2", "jtj",
                "sensitivity_shape", "condition_number", "n_rows"):
        assert key in out
    assert len(out["std_err_mm"]) == 2 and np.array(out["ci95_mm"]).shape == (2, 2)
    assert set(out["sse_mm2"]) == {"pitch", "roll"}
    assert out["sensitivity_shape"] == [2, 42]
    assert (tmp_path / "residuals_plain.png").stat().st_size > 1000
    assert "sqrt(" in (tmp_path / "compensated_model.txt").read_text()


def test_cli_identify_extended(paper_csv):
    out = json.loads(run_twin("identify", paper_csv, "--json", "--extended", check_code=0).stdout)
    assert out["comparison"]["preferred"] in ("plain", "extended")
    assert len(out["extended"]["beta"]) == 4


@pytest.mark.parametrize("mutate, needle", [
    (lambda rows: [rows[0].replace("stroke_mm", "strok")] + rows[1:], "missing column"),
    (lambda rows: rows[:4] + [rows[4].replace("195.047", "abc")] + rows[5:], "row 5, column stroke_mm"),
    (lambda rows: rows[:5] + [rows[5].replace("pitch,", "yaw,", 1)] + rows[6:], "row 6, column layer"),
    (lambda rows: rows[:2] + [rows[2].replace("184.847", "nan")] + rows[3:], "row 3, column stroke_mm"),
    (lambda rows: rows[:3], "cannot identify"),
])
def test_cli_identify_bad_input(paper_csv, tmp_path, mutate, needle):
    rows = paper_csv.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(mutate(rows)) + "\n")
    out_dir = tmp_path / "out"
    proc = run_twin("identify", bad, "--out", out_dir)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and str(bad) in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out_dir.exists()


def test_identify_refuses_fits_no_table_can_give(tmp_path):
    """Δr far beyond ±10 mm, or residuals of tens of mm, mean the rows are not from this mechanism: exit 2."""
    from twin.runner.experiments.identification import run_identify

    with pytest.raises(ValueError, match=r"delta_r4_mm = \+15.*beyond ±10 mm"):
        run_identify(synthetic(15.0, -0.65, 0.005, 1), 132.4, 250.9, False)
    import csv

    from conftest import DATA

    rows = list(csv.reader((DATA / "identification_experiments.csv").read_text().splitlines()))
    pitch = [r for r in rows[1:] if r[0] == "pitch"]
    for r, s in zip(pitch, [r[6] for r in pitch][::-1]):   # strokes in reverse order: still in range, wrong
        r[6] = s
    p = tmp_path / "rev.csv"
    p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    proc = run_twin("identify", p)
    assert proc.returncode == 2 and "does not fit the pitch rows (RMS residual 28" in proc.stderr, proc.stderr
