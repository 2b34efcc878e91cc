"""MCAP logs of real runs: exact round trip, completeness, reproducibility, tamper and truncation detection,
and the Rerun recording read back headless."""
import hashlib
import json
import shutil
import subprocess

import numpy as np
import pytest

from twin.log.mcap_log import manifest_path
from twin.log.reader import read_log
from twin.log.verify import verify
from twin.runner.experiments.run import execute
from twin.runner.inputs.scenario import parse_scenario

from conftest import run_twin

SHORT = """name = "short"
kind = "trajectory"
description = "a short logged run for the logging tests"

[run]
seed = 4
hold_s = 4.0

[controller]
mode = "compensated"
delta_r4_mm = -0.25
delta_r5_mm = -0.65

[load]
payload_kg = 2500.0

[experiment]
points = [[0.0, 1.5, -1.0], [0.6, -2.0, 2.0]]
"""


class Recorder:
    """Copies master.values at every step, next to the MCAP logger, for the round-trip check."""

    def __init__(self):
        self.rows = []
        self.layout = None

    def on_start(self, master):
        self.layout = master.layout
        if not self.rows:
            self.rows.append(master.values.copy())

    def on_step(self, master):
        self.rows.append(master.values.copy())

    def on_end(self, master, status):
        pass


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    out = tmp_path_factory.mktemp("log")
    rec = Recorder()
    scenario = parse_scenario(SHORT, "short.toml")
    res = execute(scenario, out, progress=False, extra_observers=[rec])
    assert res.status == "ok"
    return res, rec, scenario


def _log_path(res):
    return res.run_dir / f"{res.run_id}.mcap"


def test_round_trip_is_exact(logged):
    res, rec, _ = logged
    log = read_log(_log_path(res))
    rows = np.array(rec.rows)
    for inst, (offset, names) in rec.layout.items():
        ch = log.fmu(inst)
        assert len(ch.times_ns) == len(rows)
        for j, name in enumerate(names):
            np.testing.assert_array_equal(ch.columns[name], rows[:, offset + j], err_msg=f"{inst}.{name}")
    # the time base: log_time = step · h
    t = log.fmu("table").times_ns
    assert t[0] == 0 and t[1] == 1_000_000 and t[-1] == (len(t) - 1) * 1_000_000


def test_all_checks_pass_and_metadata_complete(logged, fmus):
    res, rec, scenario = logged
    path = _log_path(res)
    checks = verify(path)
    assert all(c.ok for c in checks), checks
    log = read_log(path)
    run = log.metadata["run"]
    assert run["run_id"] == res.run_id and run["scenario"] == "short" and run["seed"] == "4"
    assert run["step_size_s"] == "0.001" and "git_commit" in run and "version.mcap" in run
    assert log.metadata["parameters"]["load.payload_kg"] == "2500.0"
    arts = log.metadata["artifacts"]
    for name in ("SwingTable.fmu", "Compensator.fmu", "HydraulicCylinder.fmu", "HLTST.ssp", "scenario.toml",
                 "proto/hltst/fmu/SwingTable.proto"):
        assert name in arts
    assert arts["scenario.toml"] == hashlib.sha256(SHORT.encode()).hexdigest()
    assert arts["SwingTable.fmu"] == hashlib.sha256(fmus["SwingTable"].read_bytes()).hexdigest()
    assert log.metadata["run_end"]["steps"] == str(len(rec.rows))
    m = json.loads(manifest_path(path).read_text())
    assert m["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    events = [msg.message for msg in log.topic("/events")[0].messages]
    assert any(e.startswith("move start") for e in events) and any(e.startswith("mode change") for e in events)
    tf = log.topic("/tf")[0]
    assert tf.messages[0].child_frame_id == "table" and len(tf.times_ns) == len(rec.rows)


def test_same_scenario_same_bytes(logged, tmp_path):
    res, _, scenario = logged
    again = execute(parse_scenario(SHORT, "short.toml"), tmp_path, progress=False)
    assert again.run_id == res.run_id
    assert _log_path(again).read_bytes() == _log_path(res).read_bytes()


def _tampered(res, tmp_path, find: bytes | None = None, at: float | None = None):
    src = _log_path(res)
    dst = tmp_path / src.name
    shutil.copy(src, dst)
    shutil.copy(manifest_path(src), manifest_path(dst))
    data = bytearray(dst.read_bytes())
    pos = data.index(find) + len(find) // 2 if find is not None else int(len(data) * at)
    data[pos] ^= 0x01
    dst.write_bytes(bytes(data))
    return dst


def _failed(path):
    return {c.name for c in verify(path) if not c.ok}


def test_flipped_byte_in_a_chunk_is_detected(logged, tmp_path):
    res, _, _ = logged
    failed = _failed(_tampered(res, tmp_path, at=0.6))
    assert "records" in failed and "manifest" in failed


def test_flipped_byte_in_metadata_is_detected(logged, tmp_path):
    res, _, _ = logged
    failed = _failed(_tampered(res, tmp_path, find=b"load.payload_kg"))
    assert "records" in failed  # data-section CRC
    assert "manifest" in failed


def test_flipped_byte_in_an_attachment_is_detected(logged, tmp_path):
    res, _, _ = logged
    failed = _failed(_tampered(res, tmp_path, find=b"hold_s = 4.0"))  # only in the attached scenario.toml
    assert "attachments" in failed and "manifest" in failed


def test_truncated_log_is_reported_and_recovered(logged, tmp_path):
    res, rec, _ = logged
    src = _log_path(res)
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    from mcap.reader import make_reader

    with open(src, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 3
    last_but_one = chunks[-2]
    cut.write_bytes(data[: last_but_one.chunk_start_offset + last_but_one.chunk_length // 2])  # inside the last chunks
    proc = run_twin("verify", cut, "--recover", tmp_path / "rec.mcap", "--json")
    assert proc.returncode == 1
    out = json.loads(proc.stdout)
    records = next(c for c in out["checks"] if c["name"] == "records")
    assert not records["ok"] and "truncated" in records["detail"]
    assert 0 < out["recovered"]["messages"] < 7 * len(rec.rows) + 100
    checks = {c.name: c.ok for c in verify(tmp_path / "rec.mcap")}
    assert checks["records"] and checks["summary"] and checks["sequence"]
    log = read_log(tmp_path / "rec.mcap")
    n = len(log.fmu("table").times_ns)
    assert n > 100
    np.testing.assert_array_equal(log.fmu("table").columns["pitch_rad"], np.array(rec.rows)[:n, rec.layout["table"][0] + rec.layout["table"][1].index("pitch_rad")])


def test_cli_verify_ok_and_not_mcap(logged, tmp_path):
    res, _, _ = logged
    proc = run_twin("verify", _log_path(res), check_code=0)
    assert "verdict: OK" in proc.stdout and proc.stdout.count("PASS") == 8   # records … manifest, steps, indexes
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world" * 10)
    proc = run_twin("verify", junk)
    assert proc.returncode == 1 and "not an MCAP file" in proc.stdout


def test_replay_recording_verifies_and_reads_back(logged, tmp_path):
    res, rec, _ = logged
    rrd = tmp_path / "out.rrd"
    run_twin("replay", _log_path(res), "--save", rrd, "--every", "1", check_code=0)
    proc = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    n = len(rec.rows)
    assert rows["/table/pitch_rad"] == n and rows["/cylinders/cyl_roll_2/p_a_Pa"] == n
    assert rows["/compensator/target_pitch_rad"] == n and rows["/table/error/pitch_deg"] == n
    assert rows["/world/table"] == n and rows["/events"] >= 3
    assert rows["/world/cylinders/cyl_pitch_1"] == (n - 1) // 10 + 1 + ((n - 1) % 10 != 0)   # 10 ms grid + last
    assert "/world/table/box" in rows and "/world/pitch_layer" in rows


def test_a_chunk_reaches_the_disk_at_the_step_that_fills_it(fmus, tmp_path):
    """Steps are encoded in batches (up to ``BATCH_STEPS``), but a batch ends at the step that fills the open
    chunk: each chunk is on disk within a few steps of its last message, as if written step by step (a kill
    loses the open chunk only)."""
    from mcap.reader import make_reader

    from twin.cosim.master import Master
    from twin.cosim.ssp import read_ssp
    from twin.log.mcap_log import BATCH_STEPS
    from twin.runner.outputs.logsetup import make_logger
    from twin.runner.inputs.scenario import load_scenario
    from twin.runner.session.twin_system import ORDER

    from conftest import ROOT

    m = Master(read_ssp(fmus["HLTST"]), order=ORDER)
    logger = make_logger("chunks", tmp_path, fmus, load_scenario(ROOT / "scenarios" / "trajectory_demo.toml"))
    m.observers.append(logger)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", 0.03)
    size, appeared = logger.path.stat().st_size, []   # (step, file size) whenever the file grew
    for step in range(1, 3001):
        m.step()
        now = logger.path.stat().st_size
        if now != size:
            appeared.append(step)
            size = now
    m.terminate()
    logger.close()
    with open(logger.path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    step_ns = round(m.step_s * 1e9)
    ends = [c.message_end_time // step_ns for c in chunks if c.message_end_time // step_ns < 3000]
    # fixed batches of BATCH_STEPS would write some chunk hundreds of steps after its end: the check can fail
    assert len(ends) >= 3 and any(-end % BATCH_STEPS > 10 for end in ends[1:])
    # chunk i is written at the step after its last one at the latest (a few steps later when /tf grows a byte)
    for end in ends[1:]:
        assert any(end <= s <= end + 3 for s in appeared), (end, appeared)
