"""The live twin: wall-clock pacing (``--realtime``), live Rerun streaming (``--live``), following a record
that is still being written (``twin shadow --follow``) and drift events that state the new value."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, run_twin

SHORT_TRAJECTORY = """name = "live_short"
kind = "trajectory"
description = "a short trajectory for the live tests"

[run]
step_s = 0.001
seed = 0
hold_s = 0.5

[experiment]
points = [[0.0, 1.0, 0.0], [1.0, 1.0, -1.5]]
"""


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenario") / "live_short.toml"
    path.write_text(SHORT_TRAJECTORY)
    return path


@pytest.fixture(scope="module")
def unpaced(short_scenario, tmp_path_factory):
    """The short trajectory run flat out: its log is the reference every paced or streamed run must equal."""
    out = tmp_path_factory.mktemp("unpaced")
    res = json.loads(run_twin("run", short_scenario, "--out", out, "--json", check_code=0).stdout)
    return res, (out / res["run_id"] / f"{res['run_id']}.mcap").read_bytes()


def _log_bytes(res):
    return (ROOT / res["run_dir"] / f"{res['run_id']}.mcap").read_bytes()


# -- --realtime ---------------------------------------------------------------------------------------------
def test_realtime_paces_to_the_wall_clock_and_changes_no_byte(short_scenario, unpaced, tmp_path):
    ref, ref_log = unpaced
    t0 = time.monotonic()
    res = json.loads(run_twin("run", short_scenario, "--out", tmp_path, "--json", "--realtime", "1.0",
                              check_code=0).stdout)
    elapsed = time.monotonic() - t0
    rt = res["realtime"]
    assert rt["steps"] == round(rt["sim_s"] / 0.001) and rt["sim_s"] >= 1.4
    assert 0.95 <= rt["wall_s"] / rt["sim_s"] <= 1.05, rt          # paced stretch within 5 % of simulated time
    assert elapsed >= rt["sim_s"]                                  # the process really took that long
    for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "missed_deadlines"):
        assert rt[key] >= 0
    assert rt["lateness_p50_ms"] <= rt["lateness_p99_ms"] <= rt["lateness_max_ms"] + 1e-9
    status = json.loads((tmp_path / res["run_id"] / "status.json").read_text())
    assert status["status"] == "ok" and status["realtime"] == rt
    assert abs(status["sim_time_s"] - rt["sim_s"]) < 1e-9              # every simulated step was paced
    assert _log_bytes(res) == ref_log                              # bit for bit the unpaced run's log
    # half speed: twice the wall time
    res2 = json.loads(run_twin("run", short_scenario, "--out", tmp_path / "half", "--json", "--realtime", "2",
                               check_code=0).stdout)
    assert 0.45 <= res2["realtime"]["wall_s"] / res2["realtime"]["sim_s"] <= 0.55
    assert (tmp_path / "half" / res2["run_id"] / f"{res2['run_id']}.mcap").read_bytes() == ref_log


def test_realtime_bad_factor_is_refused(short_scenario, tmp_path):
    for bad in ("0", "-1", "1e9", "fast"):
        p = run_twin("run", short_scenario, "--out", tmp_path, "--realtime", bad, check_code=2)
        assert "--realtime" in p.stderr and "Traceback" not in p.stderr
    assert not any(tmp_path.iterdir())


def test_sigterm_stops_a_paced_run_as_an_unpaced_one(short_scenario, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "run", str(short_scenario), "--out", str(tmp_path),
                             "--realtime", "0.5"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:     # wait until the run has started stepping
        status = list(tmp_path.glob("*/status.json"))
        if status and (status[0].parent / f"{status[0].parent.name}.mcap").exists():
            break
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "interrupted by SIGTERM" in err and "Traceback" not in err, err
    run_dir = next(tmp_path.iterdir())
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["signals"] == ["SIGTERM"]
    assert 0 < status["realtime"]["sim_s"] < 3.0
    run_twin("verify", run_dir / f"{run_dir.name}.mcap", check_code=0)
