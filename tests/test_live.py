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

#: runs paced to real time and records followed as they are written: the paced tests' lane (tests/conftest.py)
pytestmark = pytest.mark.paced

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


def _served(args, live_rrd):
    """Run twin with ``--serve`` on a free 127.0.0.1 port and record what a viewer connecting to it receives (the
    rerun CLI saving the stream to ``live_rrd``); returns (URL, stdout, returncode, stderr)."""
    port, reader_port = _free_port(), _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    proc = _twin(*args, "--serve", f"127.0.0.1:{port}", "--serve-linger", "3")
    line = proc.stderr.readline()
    assert f"at {url}" in line, line
    reader = subprocess.Popen(["rerun", url, "--save", str(live_rrd), "--bind", "127.0.0.1", "--port",
                               str(reader_port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out, err = proc.communicate(timeout=180)
        time.sleep(1.0)
    finally:
        reader.send_signal(signal.SIGINT)
        try:
            reader.wait(20)
        except subprocess.TimeoutExpired:
            reader.kill()
    return url, out, proc.returncode, err


@pytest.mark.slow
def test_a_campaign_served_live_is_its_replay(tmp_path):
    """--serve on 127.0.0.1: a viewer-side recorder (the rerun CLI saving what it receives) gets the same entities
    and values as `twin replay` of the run's log."""
    live_rrd = tmp_path / "live.rrd"
    url, out, code, err = _served([*SMALL_CAMPAIGN, "--out", tmp_path / "runs", "--json"], live_rrd)
    assert code == 0, err[-3000:]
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
    from twin.log.rerun.live import parse_serve_address

    assert parse_serve_address(None) == ("127.0.0.1", 9876) and parse_serve_address("9000") == ("127.0.0.1", 9000)
    assert parse_serve_address("0.0.0.0:9001") == ("0.0.0.0", 9001)
    assert parse_serve_address("localhost") == ("localhost", 9876)


# -- drift events and twin shadow --follow ----------------------------------------------------------------------
TRUTH_DR4_AFTER = -0.20        # δ42 −0.25 → −0.20 mm: Δr4 +0.05 mm
SAMPLE_HZ = 100.0
#: a drift event is printed by the sample after the pose that trips it ends, and at most one poll (0.1 s at
#: 100 Hz: 10 samples) later; the bound adds the writer's and the follower's scheduling on a loaded machine
STATED_LIVE_SAMPLES = 25

WRITE_CSV = r"""
import sys, time
src, dst, rate, stop_at = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
lines = open(src).read().splitlines(keepends=True)
t0 = time.monotonic()
with open(dst, "w") as fh:
    fh.write(lines[0]); fh.flush()
    for i, line in enumerate(lines[1:]):
        if i == stop_at:                       # a pause, then the record truncated and written again
            time.sleep(4.0)
            fh.seek(0); fh.truncate(); fh.write(lines[0]); fh.flush()
            t0 = time.monotonic() - i / rate
        while time.monotonic() < t0 + i / rate:
            time.sleep(0.0005)
        h = len(line) // 2
        fh.write(line[:h]); fh.flush()         # half a line: the follower waits for the rest
        fh.write(line[h:]); fh.flush()
print(time.monotonic(), flush=True)
"""

WRITE_MCAP = r"""
import sys, time
import numpy as np
from mcap.writer import CompressionType, Writer
from twin.log.proto import RecordEncoder, file_descriptor, file_descriptor_set
from twin.runner.field.shadow import RECORD_COLUMNS, read_record
src, dst, rate = sys.argv[1], sys.argv[2], float(sys.argv[3])
table = read_record(src).table()
enc = RecordEncoder(len(RECORD_COLUMNS))
t0 = time.monotonic()
with open(dst, "wb") as fh:
    w = Writer(fh, chunk_size=2048, compression=CompressionType.ZSTD)
    w.start(profile="", library="test")
    sid = w.register_schema("hltst.TableRecord", "protobuf",
                            file_descriptor_set(file_descriptor("TableRecord", list(RECORD_COLUMNS), package="hltst")))
    cid = w.register_channel("/record", "protobuf", sid)
    for i, row in enumerate(table):
        while time.monotonic() < t0 + i / rate:
            time.sleep(0.0005)
        t_ns = int(round(row[0] * 1e9))
        w.add_message(cid, log_time=t_ns, data=enc.encode(row), publish_time=t_ns, sequence=i)
        fh.flush()
    w.finish()
print(time.monotonic(), flush=True)
"""


@pytest.fixture(scope="module")
def drift_record(identification_pair, tmp_path_factory):
    """Two identification runs of the twin (2.5° steps, 17 settled poses each; ``identification_pair``) exported
    at 100 Hz, the second with Δr4 0.05 mm larger and another noise seed, concatenated in time; the first run's
    identification."""
    from twin.runner.field.shadow import Record, record_from_log, write_record

    d = tmp_path_factory.mktemp("drift")
    a, b = (record_from_log(identification_pair["logs"][name], SAMPLE_HZ) for name in ("a", "b"))
    b.time_s = b.time_s + a.time_s[-1] + 1.0 / SAMPLE_HZ
    ab = Record(np.concatenate([a.time_s, b.time_s]), np.vstack([a.lengths_mm, b.lengths_mm]),
                np.concatenate([a.payload_kg, b.payload_kg]),
                np.concatenate([a.pitch_measured_deg, b.pitch_measured_deg]),
                np.concatenate([a.roll_measured_deg, b.roll_measured_deg]), source="ab")
    write_record(d / "ab.csv", ab)
    return {"csv": d / "ab.csv", "ident": identification_pair["ident"], "n_a": a.n, "dir": d}


def _offline(record, ident, *extra):
    return json.loads(run_twin("shadow", record, "--identified", ident, "--json", "--no-log", *extra,
                               check_code=0).stdout)


def test_a_drift_event_states_the_new_value_within_3_standard_errors(drift_record):
    r = _offline(drift_record["csv"], drift_record["ident"])
    t_change = drift_record["n_a"] / SAMPLE_HZ
    first_new = next(p["pose"] for p in r["pose_list"] if p["t_start_s"] >= t_change - 1e-9)
    (ev,) = r["drift_events"]
    assert ev["parameter"] == "delta_r4_mm" and ev["change_pose"] == first_new       # located, not assumed
    assert abs(ev["change_time_s"] - t_change) < 0.5
    # the latest new value (all poses after the change) and the one at detection, each within 3 se of the truth
    assert abs(ev["to_mm"] - TRUTH_DR4_AFTER) < 3 * ev["to_se_mm"], ev
    assert abs(ev["detected_to_mm"] - TRUTH_DR4_AFTER) < 3 * ev["detected_to_se_mm"], ev
    assert ev["estimate_poses"] == [first_new, r["poses"]] and ev["to_se_mm"] < ev["detected_to_se_mm"]
    # the window that tripped the rule straddles the change: its value is far from the truth (the old report)
    assert abs(ev["window_to_mm"] - TRUTH_DR4_AFTER) > 10 * ev["to_se_mm"]
    assert ev["time_s"] == next(e["time_s"] for e in r["estimates"] if e["pose"] == ev["pose"])   # first detection


def _read_lines(stream, into):
    for line in iter(stream.readline, ""):
        into.append((time.monotonic(), line))


def test_follow_a_csv_record_written_at_its_sample_rate(drift_record, tmp_path):
    import threading

    live = tmp_path / "live.csv"
    writer = subprocess.Popen([sys.executable, "-c", WRITE_CSV, str(drift_record["csv"]), str(live), str(SAMPLE_HZ),
                               "-1"], stdout=subprocess.PIPE, text=True)
    while not live.exists():
        time.sleep(0.01)
    proc = _twin("shadow", "--follow", live, "--identified", drift_record["ident"], "--json", "--no-log",
                 "--idle-s", "1.0")
    err = []
    reader = threading.Thread(target=_read_lines, args=(proc.stderr, err), daemon=True)
    reader.start()
    out = proc.stdout.read()
    proc.wait(120)
    reader.join(10)
    writer_done = float(writer.communicate(timeout=60)[0])
    assert proc.returncode == 0, "".join(l for _, l in err)[-3000:]
    drift = [(t, l) for t, l in err if l.startswith("DRIFT")]
    assert len(drift) == 1 and drift[0][0] < writer_done           # printed while the record was being written
    offline = _offline(live, drift_record["ident"])
    assert json.loads(out) == offline                                # the final JSON is the offline one
    ev = offline["drift_events"][0]
    pose = offline["pose_list"][ev["pose"] - 1]
    last_sample = round((pose["t_end_s"] - 0.0) * SAMPLE_HZ) + 1      # samples up to the tripping pose's end
    import re

    read = int(re.search(r"\[live: (\d+) samples read\]", drift[0][1]).group(1))
    assert 1 <= read - last_sample <= STATED_LIVE_SAMPLES, (read, last_sample)
    assert f"{ev['parameter']} {ev['from_mm']:+.5f}" in drift[0][1]
    assert any("ended: no growth for 1 s" in l for _, l in err)


def test_follow_an_mcap_record_being_written(drift_record, tmp_path):
    live = tmp_path / "live.mcap"
    writer = subprocess.Popen([sys.executable, "-c", WRITE_MCAP, str(drift_record["csv"]), str(live),
                               str(4 * SAMPLE_HZ)], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 60
    while not live.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    p = _twin("shadow", "--follow", live, "--identified", drift_record["ident"], "--json", "--no-log",
              "--idle-s", "20")
    out, err = p.communicate(timeout=120)
    writer.communicate(timeout=60)
    assert p.returncode == 0, err[-3000:]
    assert "ended: the MCAP record was finished" in err and err.count("DRIFT") == 1   # the footer ends it
    assert json.loads(out) == _offline(live, drift_record["ident"])


def test_follow_a_record_that_stops_mid_line(drift_record, tmp_path):
    lines = drift_record["csv"].read_text().splitlines(keepends=True)
    whole = tmp_path / "whole.csv"
    whole.write_text("".join(lines[:301]))
    cut = tmp_path / "cut.csv"
    cut.write_text("".join(lines[:301]) + lines[301][:17])        # the writer stopped in the middle of a line
    p = run_twin("shadow", "--follow", cut, "--json", "--no-log", "--idle-s", "0.3", check_code=0)
    assert f"{cut}:302: the last line is incomplete" in p.stderr and "left out" in p.stderr
    assert json.loads(p.stdout) == json.loads(run_twin("shadow", whole, "--json", "--no-log", check_code=0).stdout)
    # offline, the same file is refused at that line
    assert f"{cut}:302:" in run_twin("shadow", cut, "--no-log", check_code=2).stderr


def test_follow_a_record_truncated_and_rewritten(drift_record, tmp_path):
    live = tmp_path / "live.csv"
    writer = subprocess.Popen([sys.executable, "-c", WRITE_CSV, str(drift_record["csv"]), str(live),
                               str(4 * SAMPLE_HZ), "300"], stdout=subprocess.PIPE, text=True)
    while not live.exists():
        time.sleep(0.01)
    p = _twin("shadow", "--follow", live, "--no-log", "--idle-s", "10")
    out, err = p.communicate(timeout=120)
    writer.kill()
    writer.wait()
    assert p.returncode == 2 and "Traceback" not in err, err
    assert f"{live}: the record was truncated while followed" in err or "rewritten while followed" in err


def test_a_shadow_served_live_is_its_recording(drift_record, tmp_path):
    live_rrd = tmp_path / "live.rrd"
    url, out, code, err = _served(["shadow", drift_record["csv"], "--identified", drift_record["ident"], "--out",
                                   tmp_path / "out", "--json"], live_rrd)
    assert code == 0, err[-3000:]
    got, want = _entities(live_rrd), _entities(tmp_path / "out" / "shadow.rrd")
    assert sorted(got) == sorted(want) and "/shadow/pitch/residual_deg" in want
    for path in want:
        assert got[path] == want[path], path


def test_follow_ends_on_ctrl_c_with_the_offline_results(drift_record, tmp_path):
    p = _twin("shadow", "--follow", drift_record["csv"], "--identified", drift_record["ident"], "--json", "--no-log",
              "--idle-s", "600")
    time.sleep(4.0)                   # it has read the whole file and waits for more
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0 and "ended: interrupted (Ctrl-C or SIGTERM)" in err, err[-2000:]
    assert json.loads(out) == _offline(drift_record["csv"], drift_record["ident"])


def test_the_incremental_settled_poses_are_the_offline_ones(drift_record):
    from twin.core.tracking import SettledSegmenter, settled_segments
    from twin.runner.field.shadow import read_record

    rec = read_record(drift_record["csv"])
    want = settled_segments(rec.time_s, rec.lengths_mm, rec.payload_kg, 0.02, 0.2)
    for tol, dwell in ((0.02, 0.2), (0.005, 0.05), (0.5, 1.0)):
        seg = SettledSegmenter(rec.step_s, tol, dwell)
        got = [s for k in range(rec.n) for s in seg.feed(rec.time_s[k], rec.lengths_mm[k], rec.payload_kg[k])]
        got += seg.finish()
        assert got == settled_segments(rec.time_s, rec.lengths_mm, rec.payload_kg, tol, dwell)
        assert len(seg._t) <= rec.n - got[-1][0] if got else True        # only the current run is kept
    assert len(want) == 34


def test_the_pacer_reports_lateness_and_warns_when_it_cannot_keep_up():
    from twin.cosim.pacing import Pacer

    class Clock:                       # a fake wall clock: each step costs ``cost`` seconds of "work"
        def __init__(self):
            self.now, self.slept = 100.0, 0.0

        def __call__(self):
            return self.now

        def sleep(self, s):
            self.slept += s
            self.now += s + 50e-6      # every sleep overshoots by 50 µs

    class Master:
        step_s, time_offset_s, time_s = 0.001, 0.0, 0.0

    clock, warnings, m = Clock(), [], Master()
    pacer = Pacer(1.0, warn=warnings.append, clock=clock, sleep=clock.sleep)
    pacer.on_start(m)
    for k in range(1, 1001):           # 0.2 ms of work per 1 ms step: keeps the pace
        clock.now += 0.0002
        m.time_s = k * 0.001
        pacer.on_step(m)
    st = pacer.status()
    assert st["steps"] == 1000 and st["missed_deadlines"] == 0 and st["kept_pace"] and not warnings
    assert abs(st["wall_s"] - 1.0) < 1e-3 and 0.050 <= st["lateness_p50_ms"] <= 0.053     # the 50 µs overshoot
    for k in range(1001, 1401):        # then 1.5 ms of work per step: falls behind, 0.5 ms more per step
        clock.now += 0.0015
        m.time_s = k * 0.001
        pacer.on_step(m)
    st = pacer.status()
    assert not st["kept_pace"] and len(warnings) == 1 and "cannot keep the pace of 1×" in warnings[0]
    assert 0.19 < st["lateness_max_ms"] / 1e3 < 0.21                 # 400 steps × 0.5 ms behind
    assert st["missed_deadlines"] == 400 - 1                          # all but the first (0.55 ms) are > 1 ms late
    assert st["lateness_p99_ms"] <= st["lateness_max_ms"]


def test_a_viewer_that_does_not_keep_up_costs_drops_not_time():
    """The run loop hands over without waiting: with a sink that takes 50 ms per item, a 100 000-step run still
    steps at full speed, the bounded queue drops what does not fit, and kept = sent + dropped."""
    import threading

    from twin.log.rerun import live as live_mod

    class FakeMaster:
        step_s, time_offset_s, time_s, step_index = 0.001, 0.0, 0.0, 0
        order = ["a"]
        layout = {"a": (0, ["x", "y"])}
        n_recorded = 2
        parameters = {"a": {"p": 1.0}}
        values = np.zeros(2)
        observers = []

        def index(self, inst, name):
            return ["x", "y"].index(name)

    release = threading.Event()

    class SlowStream(live_mod.LiveStream):
        def _open(self):
            return object()

        def _send(self, rec, item):
            release.wait(0.05)
            if item[0] == "rows":
                self.counts["rows_sent"] += len(item[1])

    stream = SlowStream(live_mod.Sink("connect", "rerun+http://127.0.0.1:1/proxy"), {}, rate_hz=1000.0)
    m = FakeMaster()
    stream.on_start(m)
    t0 = time.perf_counter()
    worst = 0.0
    for k in range(1, 100001):
        m.time_s = k * 0.001
        m.values[:] = (k, -k)
        a = time.perf_counter()
        stream.on_step(m)
        worst = max(worst, time.perf_counter() - a)
    loop_s = time.perf_counter() - t0
    release.set()
    stream.close("ok")
    st = stream.status()
    assert loop_s < 5.0 and worst < 0.05, (loop_s, worst)           # never waited for the sink
    assert st["items_dropped"] > 0 and st["rows_dropped"] > 0
    assert st["rows_kept"] == 100001 and st["rows_sent"] + st["rows_dropped"] == st["rows_kept"]


def test_follow_with_live_streams_the_twin_beside_the_growing_record(drift_record, tmp_path):
    """--follow --serve: the FMU steps sample by sample as the record grows; a viewer gets the entities and values
    of the shadow.rrd written when the follow ends (the /run metadata aside: no log is written while following)."""
    live = tmp_path / "live.csv"
    writer = subprocess.Popen([sys.executable, "-c", WRITE_CSV, str(drift_record["csv"]), str(live),
                               str(4 * SAMPLE_HZ), "-1"], stdout=subprocess.PIPE, text=True)
    while not live.exists():
        time.sleep(0.01)
    live_rrd = tmp_path / "live.rrd"
    url, out, code, err = _served(["shadow", "--follow", live, "--idle-s", "1", "--out", tmp_path / "out"], live_rrd)
    writer.communicate(timeout=60)
    assert code == 0, err[-3000:]
    got, want = _entities(live_rrd), _entities(tmp_path / "out" / "shadow.rrd")
    assert sorted(got) == sorted(want)
    for path in want:
        if path != "/run":
            assert got[path] == want[path], path
    assert len(got["/shadow/roll/residual_deg"]) == 1156
