"""Fault injection on the real twin: each fault is detected, reported, and the log stays complete."""
import json
import signal
import subprocess
import sys
import time

import pytest

from twin.log.verify import verify

from conftest import ROOT, run_twin

TEMPLATE = """name = "fault_{kind}"
kind = "identification"
[experiment]
step_deg = 2.5
[[faults]]
time_s = 1.5
instance = "{instance}"
kind = "{kind}"
"""


@pytest.mark.parametrize("kind, instance, needle", [
    ("incl_stuck", "table", "inclinometer stuck"),
    ("incl_dropout", "table", "inclinometer reading lost"),
    ("sensor_drift", "cyl_pitch_1", "pitch cylinders diverge"),
    ("supply_loss", "cyl_roll_2", "roll cylinders diverge"),
    ("leakage", "cyl_pitch_2", "pitch cylinders diverge"),
    ("end_stop", "cyl_roll_1", "roll cylinders diverge"),
    ("fmu_error", "cyl_pitch_2", "cyl_pitch_2: fmi2DoStep returned fmi2Discard at t=1.500000 s"),
])
def test_fault_is_detected_and_the_log_verifies(tmp_path, kind, instance, needle):
    scen = tmp_path / "f.toml"
    scen.write_text(TEMPLATE.format(kind=kind, instance=instance))
    proc = run_twin("run", scen, "--out", tmp_path / "out", "--json")
    assert proc.returncode == 1, proc.stderr
    res = json.loads(proc.stdout)
    assert res["status"] in ("fault", "failed") and needle in res["error"]
    run_dir = tmp_path / "out" / res["run_id"]
    log = run_dir / f"{res['run_id']}.mcap"
    checks = verify(log)
    assert all(c.ok for c in checks), checks
    from twin.log.reader import read_log

    events = [m.message for m in read_log(log).topic("/events")[0].messages]
    assert any(e.startswith("fault injected: " + kind) for e in events)
    assert any(e.startswith("fault:") for e in events)
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == res["status"]


def test_fault_entry_validation(tmp_path):
    scen = tmp_path / "f.toml"
    scen.write_text(TEMPLATE.format(kind="supply_loss", instance="table"))
    proc = run_twin("run", scen, "--out", tmp_path / "out")
    assert proc.returncode == 2 and "faults[0].kind" in proc.stderr and ":8:" in proc.stderr


def test_sigkill_leaves_a_recoverable_log(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "campaign", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    log = None
    while time.time() < deadline:
        logs = list(out.glob("*/*.mcap"))
        if logs and logs[0].stat().st_size > 3_000_000:  # attachments (~1.2 MB) and several chunks (of ~25 MB)
            log = logs[0]
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert log is not None, "the run ended before a chunk was written"
    res = json.loads(run_twin("verify", log, "--recover", tmp_path / "rec.mcap", "--json").stdout)
    records = next(c for c in res["checks"] if c["name"] == "records")
    assert not records["ok"] and "truncated" in records["detail"]
    assert res["recovered"]["messages"] > 1000
    checks = {c.name: c.ok for c in verify(tmp_path / "rec.mcap")}
    assert checks["records"] and checks["summary"] and checks["sequence"] and checks["attachments"]


TRAJECTORY = """name = "traj_{kind}"
kind = "trajectory"
[experiment]
points = [[0.0, 2.0, 0.0], [1.0, -2.0, 1.0], [2.0, 0.0, 0.0]]
[[faults]]
time_s = 0.3
instance = "table"
kind = "{kind}"
"""


@pytest.mark.parametrize("kind, needle, before_s", [
    ("incl_dropout", "inclinometer reading lost (NaN) at t=0.301 s", 0.31),
    ("incl_stuck", "inclinometer stuck", 2.0),
])
def test_inclinometer_faults_are_detected_in_a_trajectory(tmp_path, kind, needle, before_s):
    scen = tmp_path / "t.toml"
    scen.write_text(TRAJECTORY.format(kind=kind))
    proc = run_twin("run", scen, "--out", tmp_path / "out", "--json")
    assert proc.returncode == 1, proc.stderr
    res = json.loads(proc.stdout)
    assert res["status"] == "fault" and needle in res["error"], res["error"]
    t = float(res["error"].split("at t=")[1].split(" s")[0])
    assert 0.3 <= t <= before_s
    log = tmp_path / "out" / res["run_id"] / f"{res['run_id']}.mcap"
    assert all(c.ok for c in verify(log))


def test_healthy_noise_free_inclinometer_is_not_called_stuck(tmp_path):
    """No noise and the coarsest quantum allowed: readings stay constant between quantum steps; a 0.1° step
    table must still not be reported stuck."""
    scen = tmp_path / "t.toml"
    scen.write_text('name = "quiet"\nkind = "trajectory"\n[plant]\nincl_noise_deg = 0.0\nincl_quantum_deg = 0.1\n'
                    '[experiment]\npoints = [[0.0, 0.1, 0.0], [0.6, 0.2, -0.1], [1.2, 0.3, -0.2], [1.8, -0.3, 0.3]]\n')
    proc = run_twin("run", scen, "--out", tmp_path / "out", "--json", "--no-log")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["status"] == "ok"


@pytest.mark.parametrize("kind, needle", [("incl_dropout", "inclinometer reading lost"),
                                          ("incl_stuck", "inclinometer stuck")])
def test_inclinometer_faults_are_detected_in_a_uniform_design(tmp_path, kind, needle):
    scen = tmp_path / "u.toml"
    scen.write_text(f'name = "u_{kind}"\nkind = "uniform_design"\n[experiment]\nruns = 3\npayloads_kg = [0]\n'
                    f'controllers = ["linear"]\n[[faults]]\ntime_s = 0.5\ninstance = "table"\nkind = "{kind}"\n')
    proc = run_twin("run", scen, "--out", tmp_path / "out", "--json", "--no-log")
    assert proc.returncode == 1, proc.stderr
    res = json.loads(proc.stdout)
    assert res["status"] == "fault" and needle in res["error"], res["error"]
