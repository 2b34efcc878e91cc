"""Sweeps on a local Dask cluster with 2 workers (small N)."""
import json

from conftest import ROOT, run_twin

SWEEP = """name = "tiny"
base = "{base}"
samples = 1
seed = 3
spec_percent = 1.0
[draw]
payload_kg = [2500.0, 2500.0]
[[classes]]
name = "ok"
tolerance_mm = 0.03
[[classes]]
name = "huge"
tolerance_mm = 40.0
[set]
"experiment.runs" = 3
"experiment.step_deg" = 5.0
"experiment.controllers" = ["linear", "compensated"]
"""


def test_sweep_runs_records_failures_and_resumes(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(SWEEP.format(base=ROOT / "scenarios" / "campaign.toml"))
    out = tmp_path / "out"
    proc = run_twin("sweep", f, "--workers", "2", "--out", out, "--json")
    res = json.loads(proc.stdout)
    assert res["tasks"] == 2 and res["scheduler"] == "dask-local"
    assert res["completed"] == 1 and res["failed"] == 1 and proc.returncode == 1
    assert res["failures"][0]["error"] and res["failures"][0]["task_id"].startswith("huge-")
    ok = next(c for c in res["classes"] if c["class"] == "ok")
    assert 0.0 <= ok["controllers"]["compensated"]["rated"]["yield"] <= 1.0
    assert res["worst_cases"][0]["run_id"].startswith("campaign-")
    runs = list((out / "tiny" / "runs").glob("*/*.mcap"))
    assert len(runs) >= 1  # each task wrote its own log
    again = json.loads(run_twin("sweep", f, "--workers", "2", "--out", out, "--json").stdout)
    assert again["skipped_existing"] == 2 and again["completed"] == 1


def test_sweep_bad_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\nsampels = 3\n[[classes]]\nname = "a"\ntolerance_mm = 0.1\n')
    proc = run_twin("sweep", f, "--out", tmp_path)
    assert proc.returncode == 2 and "sampels" in proc.stderr and ":2:" in proc.stderr


def test_shipped_sweep_file_is_valid():
    from twin.runner.sweep import load_sweep, make_tasks

    s = load_sweep(ROOT / "scenarios" / "sweep_tolerance.toml")
    assert [c[1] for c in s.classes] == [0.01, 0.03, 0.1]
    tasks = make_tasks(s)
    assert len(tasks) == 3 * s.samples and len({t["task_id"] for t in tasks}) == len(tasks)
    assert make_tasks(s) == tasks  # deterministic draws
    assert max(abs(d) for t in tasks if t["class"] == "pm0.01" for d in t["deltas_mm"]) <= 0.01
