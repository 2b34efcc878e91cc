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
    from twin.log.replay import read_log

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
