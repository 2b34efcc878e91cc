"""Sweeps on a local Dask cluster with 2 workers (small N)."""
import json
import re

import pytest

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


@pytest.mark.slow
def test_sweep_runs_records_failures_and_resumes(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(SWEEP.format(base=ROOT / "scenarios" / "campaign.toml"))
    out, work = tmp_path / "out", tmp_path / "work"
    work.mkdir()
    proc = run_twin("sweep", f, "--workers", "2", "--out", out, "--json", cwd=work)
    assert list(work.iterdir()) == []   # Dask's scratch space, the FMU build: never in the working folder
    res = json.loads(proc.stdout)
    assert res["tasks"] == 2 and res["scheduler"] == "dask-local"
    assert res["completed"] == 1 and res["failed"] == 1 and proc.returncode == 1
    assert res["failures"][0]["error"] and res["failures"][0]["task_id"].startswith("huge-")
    ok = next(c for c in res["classes"] if c["class"] == "ok")
    assert 0.0 <= ok["controllers"]["compensated"]["rated"]["yield"] <= 1.0
    assert res["worst_cases"][0]["run_id"].startswith("campaign-")
    runs = list((out / "tiny" / "runs").glob("*/*.mcap"))
    assert len(runs) >= 1  # each task wrote its own log
    assert res["retries"] == 0 and not res["warnings"]
    # damage before resuming: the ok task's result truncated, the mark of a killed attempt, a stale file in its
    # finished run folder; the failed task's result intact (skipped)
    ok_task = next(p for p in (out / "tiny" / "tasks").glob("ok-*.json"))
    run_dir = out / "tiny" / "runs" / json.loads(ok_task.read_text())["run_id"]
    ok_task.write_text('{"task": {"task_id"')
    (out / "tiny" / "runs" / f".tmp-{ok_task.stem}-dead").mkdir()
    (run_dir / "stale.txt").write_text("from an earlier attempt")
    folders = sorted(p.name for p in (out / "tiny" / "runs").iterdir() if not p.name.startswith("."))
    proc = run_twin("sweep", f, "--workers", "2", "--out", out, "--json")
    assert "Traceback" not in proc.stderr and "warning" in proc.stderr and ok_task.name in proc.stderr
    again = json.loads(proc.stdout)
    assert again["skipped_existing"] == 1 and again["completed"] == 1 and again["failed"] == 1
    assert again["retries"] == 1 and again["retried_tasks"] == {ok_task.stem: 1} and again["warnings"]
    # the rerun replaced the run folder: same names, no -r2, no temporaries, no stale file
    assert sorted(p.name for p in (out / "tiny" / "runs").iterdir()) == folders
    assert not (run_dir / "stale.txt").exists() and (run_dir / "status.json").exists()
    assert json.loads(ok_task.read_text())["attempt"] == 2


def test_sweep_bad_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\nsampels = 3\n[[classes]]\nname = "a"\ntolerance_mm = 0.1\n')
    proc = run_twin("sweep", f, "--out", tmp_path)
    assert proc.returncode == 2 and "sampels" in proc.stderr and ":2:" in proc.stderr


def test_shipped_sweep_file_is_valid():
    from twin.runner.sweep.sweep import load_sweep, make_tasks

    s = load_sweep(ROOT / "scenarios" / "sweep_tolerance.toml")
    assert [c[1] for c in s.classes] == [0.01, 0.03, 0.1]
    tasks = make_tasks(s)
    assert len(tasks) == 3 * s.samples and len({t["task_id"] for t in tasks}) == len(tasks)
    assert make_tasks(s) == tasks  # deterministic draws
    assert max(abs(d) for t in tasks if t["class"] == "pm0.01" for d in t["deltas_mm"]) <= 0.01


# -- reliability: the sweep file is checked before anything runs; reruns replace incomplete outputs ----------
from hypothesis import given, settings, strategies as st

from twin.runner.inputs.scenario import ScenarioError
from twin.runner.sweep.sweep import MAX_SEED, SAFE_NAME, load_sweep

BASE = ROOT / "scenarios" / "campaign.toml"


def _sweep_file(tmp_path, top="", classes='[[classes]]\nname = "a"\ntolerance_mm = 0.1\n'):
    f = tmp_path / "s.toml"
    f.write_text(("" if "base =" in top else f'base = "{BASE}"\n') + f"{top}\n{classes}")
    return f


@settings(max_examples=25, deadline=None)
@given(name=st.text(max_size=70), seed=st.integers(-2**70, 2**70))
def test_sweep_names_and_seeds_are_checked(tmp_path_factory, name, seed):
    tmp = tmp_path_factory.mktemp("sw")
    quoted = "".join(c if c.isprintable() and c not in '"\\' else f"\\U{ord(c):08x}" for c in name)
    f = _sweep_file(tmp, f'name = "{quoted}"\nseed = {seed}')
    good = bool(SAFE_NAME.fullmatch(name)) and 0 <= seed <= MAX_SEED
    try:
        s = load_sweep(f)
    except ScenarioError as exc:
        assert not good, exc
        assert re.match(rf"{re.escape(str(f))}:\d+: (name|seed): ", str(exc)), exc
        return
    assert good and s.name == name and s.seed == seed


@pytest.mark.parametrize("top,classes,key", [
    ('name = "s"', '[[classes]]\nname = "../x"\ntolerance_mm = 0.1\n', "classes[0].name"),
    ('name = "s"', '[[classes]]\nname = "a/b"\ntolerance_mm = 0.1\n', "classes[0].name"),
    ('name = "s"', '[[classes]]\nname = "a"\ntolerance_mm = 0.1\n[[classes]]\nname = "a"\ntolerance_mm = 0.2\n',
     "classes[1].name"),
    ('name = "s"', '[[classes]]\nname = "a"\ntolerance_mm = 1e9\n', "classes[0].tolerance_mm"),
    ('name = "s"\nsamples = 100000', None, "samples"),
    ('name = "s"\nspec_percent = nan', None, "spec_percent"),
    ('name = "s"\n[draw]\npayload_kg = [0, 1e300]', None, "draw.payload_kg"),
    ('name = "/etc"', None, "name"),
    ('name = "s"\nbase = "/no/such/base.toml"', None, "base"),
])
def test_sweep_file_errors_name_line_and_key(tmp_path, top, classes, key):
    f = _sweep_file(tmp_path, top, *([classes] if classes else []))
    proc = run_twin("sweep", f, "--out", tmp_path / "out")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert re.search(rf"{re.escape(str(f))}:\d+: {re.escape(key)}: ", proc.stderr), proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_killed_worker_is_rescheduled_without_a_duplicate_run_folder(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    f = tmp_path / "one.toml"
    f.write_text(SWEEP.format(base=BASE).replace('[[classes]]\nname = "huge"\ntolerance_mm = 40.0\n', ""))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "sweep", str(f), "--workers", "1", "--out", str(out),
                             "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:  # the task is logging (attachments + a first chunk)
        logs = list(out.glob("tiny/runs/.tmp-*/*/*.mcap"))
        if logs and logs[0].stat().st_size > 1_500_000:
            break
        time.sleep(0.02)
    (attempts,) = out.glob("tiny/tasks/*.attempts")
    os.kill(int(attempts.read_text().split()[0]), signal.SIGKILL)  # the worker process running the task
    stdout, stderr = proc.communicate(timeout=300)
    res = json.loads(stdout)
    assert proc.returncode == 0 and res["completed"] == 1, stderr[-2000:]
    assert res["retries"] == 1 and res["retried_tasks"] == {attempts.name.split(".")[0]: 1}
    assert len(list((out / "tiny" / "runs").iterdir())) == 1  # one folder, no -r2, no temporaries


def test_a_sweep_at_one_payload_only_aggregates_that_load():
    """A sweep whose campaigns validate at no load only (experiment.payloads_kg=[0.0]) aggregates that load and
    states none for the rated one (it ended in 'max() arg is an empty sequence' before)."""
    from twin.runner.sweep.sweep import aggregate

    def result(i, err):
        return {"status": "ok", "run_id": f"r{i}", "task": {"class": "pm0.01", "tolerance_mm": 0.01, "task_id": i},
                "summary": {"validation": [
                    {"controller": c, "payload_kg": 0.0, "max_abs_error_percent": e,
                     "mean_abs_error_percent": e / 3} for c, e in (("linear", 10 * err), ("compensated", err))]}}

    agg = aggregate([result(0, 0.5), result(1, 2.0)], spec_percent=1.0)
    (entry,) = agg["classes"]
    comp = entry["controllers"]["compensated"]
    assert set(comp) == {"no_load"}
    assert comp["no_load"]["yield"] == 0.5
    assert comp["no_load"]["max_abs_error_percent"]["max"] == 2.0
    assert agg["worst_cases"][0]["run_id"] == "r1"
    from twin.runner.sweep.sweep import summary_lines

    lines = summary_lines({**agg, "completed": 2, "tasks": 2, "failed": 0, "skipped_existing": 0,
                           "scheduler": "local", "out": "logs/sweep"})
    assert any("compensated" in ln and "no load  50.0 %" in ln and "rated" not in ln for ln in lines), lines
