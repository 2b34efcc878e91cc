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


# -- --live ---------------------------------------------------------------------------------------------------
SMALL_CAMPAIGN = ["campaign", "--set", "experiment.step_deg=2.5", "--set", "experiment.max_deg=2.5", "--set",
                  "experiment.runs=3", "--set", "experiment.payloads_kg=[0.0]", "--set",
                  'experiment.controllers=["linear"]']


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _twin(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "twin.cli", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, **kw)


def _entities(rrd):
    """Entity path -> {(sim_time ns or None for static, column): value} of a Rerun recording (the last value of
    each cell), read with Rerun's own reader; the recording's properties (wall-clock start) left out."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.entity_path.startswith("/__properties"):
            continue
        rb = chunk.to_record_batch()
        cells = out.setdefault(chunk.entity_path, {})
        t = rb.column("sim_time").cast("int64").to_pylist() if "sim_time" in rb.schema.names else \
            [None] * rb.num_rows
        for name in rb.schema.names:
            if name.startswith("rerun.") or name in ("sim_time", "log_time", "log_tick"):
                continue
            col = rb.column(name).to_pylist()
            for i, v in enumerate(col):
                if v is not None:
                    cells[(t[i], name)] = v
    return out


def test_a_campaign_served_live_is_its_replay(tmp_path):
    """--serve on 127.0.0.1: a viewer-side recorder (the rerun CLI saving what it receives) gets the same entities
    and values as `twin replay` of the run's log."""
    port, reader_port = _free_port(), _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    proc = _twin(*SMALL_CAMPAIGN, "--out", tmp_path / "runs", "--json", "--serve", f"127.0.0.1:{port}",
                 "--serve-linger", "3")
    line = proc.stderr.readline()
    assert f"serving the run at {url}" in line, line
    live_rrd = tmp_path / "live.rrd"
    reader = subprocess.Popen(["rerun", url, "--save", str(live_rrd), "--bind", "127.0.0.1", "--port",
                               str(reader_port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-3000:]
        time.sleep(1.0)
    finally:
        reader.send_signal(signal.SIGINT)
        try:
            reader.wait(20)
        except subprocess.TimeoutExpired:
            reader.kill()
    res = json.loads(out)
    live = res["live"]
    assert live["sink"] == "serve" and live["url"] == url and live["rows_dropped"] == 0 and live["problem"] is None
    assert live["rows_sent"] == live["rows_kept"] > 100
    log = tmp_path / "runs" / res["run_id"] / f"{res['run_id']}.mcap"
    replay_rrd = tmp_path / "replay.rrd"
    run_twin("replay", log, "--save", replay_rrd, check_code=0)
    got, want = _entities(live_rrd), _entities(replay_rrd)
    assert sorted(got) == sorted(want) and len(want) > 100
    for path in want:
        assert got[path] == want[path], path
    status = json.loads((log.parent / "status.json").read_text())
    assert status["live"]["rows_sent"] == live["rows_sent"]


def test_no_viewer_and_a_viewer_that_goes_away_leave_the_log_unchanged(short_scenario, unpaced, tmp_path):
    ref, ref_log = unpaced
    dead = f"rerun+http://127.0.0.1:{_free_port()}/proxy"       # nothing listens there
    res = json.loads(run_twin("run", short_scenario, "--out", tmp_path / "none", "--json", "--connect", dead,
                              check_code=0).stdout)
    assert res["status"] == "ok" and _log_bytes(res) == ref_log
    assert res["live"]["rows_sent"] == 0 and res["live"]["rows_dropped"] == res["live"]["rows_kept"] > 100
    assert "nothing listens" in res["live"]["problem"]
    # a viewer (a gRPC proxy on 127.0.0.1) killed while the paced run streams to it
    port = _free_port()
    server = subprocess.Popen(["rerun", "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        import socket

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        out_dir = tmp_path / "gone"
        proc = _twin("run", short_scenario, "--out", out_dir, "--json", "--realtime", "1.0", "--connect",
                     f"rerun+http://127.0.0.1:{port}/proxy")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(out_dir.glob("*/*.mcap")):
            time.sleep(0.02)
        time.sleep(0.5)                 # the paced run streams for 1.5 s: the viewer goes away in the middle
        server.kill()
        server.wait(10)
        out, err = proc.communicate(timeout=120)
    finally:
        if server.poll() is None:
            server.kill()
    assert proc.returncode == 0, err[-3000:]
    res = json.loads(out)
    assert res["status"] == "ok" and _log_bytes(res) == ref_log
    assert 0.95 <= res["realtime"]["wall_s"] / res["realtime"]["sim_s"] <= 1.05      # not held back
    assert res["live"]["rows_kept"] == round(res["realtime"]["sim_s"] * 100) + 1      # 100 Hz and step 0


def test_live_bad_options_are_refused(short_scenario, tmp_path):
    for args, msg in ((["--connect", "http://x"], "not a Rerun gRPC URL"), (["--serve", "a:b:c"], "--serve"),
                      (["--serve", "127.0.0.1:99999"], "not within [1, 65535]"),
                      (["--live", "--live-rate", "0"], "--live-rate"),
                      (["--connect", "rerun+http://127.0.0.1:1/proxy", "--serve", "1"], "give one")):
        p = run_twin("run", short_scenario, "--out", tmp_path, *args, check_code=2)
        assert msg in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
    assert not any(tmp_path.iterdir())
    from twin.log.live import parse_serve_address

    assert parse_serve_address(None) == ("127.0.0.1", 9876) and parse_serve_address("9000") == ("127.0.0.1", 9000)
    assert parse_serve_address("0.0.0.0:9001") == ("0.0.0.0", 9001)
    assert parse_serve_address("localhost") == ("localhost", 9876)
