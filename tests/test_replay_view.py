"""Replays of a real short run: what the recording holds (integer-ns times equal to the MCAP's, the 10 ms arrow
grid with the last step, the payload only while it is on, /params and metadata, every blueprint view's
queries matched by recorded entities) and the real Rerun viewer rendering it headless."""

import numpy as np
import pytest
from mcap.reader import make_reader

from twin.runner.logtools.replay_scene import query_matches, screenshot, view_specs, viewer_unavailable
from twin.runner.experiments.run import execute
from twin.runner.inputs.scenario import parse_scenario

from conftest import run_twin

TWO_PAYLOADS = """name = "two_payloads"
kind = "uniform_design"
description = "a short logged run for the replay tests: one controller at 0 kg and at 2500 kg"

[run]
seed = 3

[experiment]
runs = 3
payloads_kg = [0.0, 2500.0]
controllers = ["linear"]
"""


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    res = execute(parse_scenario(TWO_PAYLOADS, "two_payloads.toml"), out, progress=False)
    assert res.status == "ok", res.error
    log = res.run_dir / f"{res.run_id}.mcap"
    rrd = out / "default.rrd"
    run_twin("replay", log, "--save", rrd, check_code=0)
    return log, rrd


def _chunks(rrd):
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _times(batches):
    return np.concatenate([b.column("sim_time").cast("int64").to_numpy() for b in batches
                           if "sim_time" in b.schema.names])


def _log_times(log, topic):
    with open(log, "rb") as fh:
        return np.array([m.log_time for _, _, m in make_reader(fh).iter_messages(topics=[topic])], dtype=np.int64)


def test_every_view_has_data(replayed):
    _, rrd = replayed
    chunks = _chunks(rrd)
    rows = {p: sum(b.num_rows for b in bs) for p, bs in chunks.items()}
    for view in view_specs():
        for q in view["contents"]:
            hit = [p for p in rows if query_matches(q, p) and rows[p] > 0]
            assert hit, f"view {view['name']!r}: query {q} matches no recorded entity"
            if not q.endswith("/**"):
                assert rows[q] > 0


def test_times_are_the_logs_integer_ns_on_an_exact_grid(replayed, tmp_path):
    log, rrd = replayed
    t_log = _log_times(log, "/fmu/table")
    chunks = _chunks(rrd)
    want = np.union1d(t_log[t_log % 10_000_000 == 0], t_log[-1:])      # default 100 Hz + the last step
    assert np.array_equal(np.sort(_times(chunks["/table/pitch_rad"])), want)
    assert np.array_equal(np.sort(_times(chunks["/world/cylinders/cyl_roll_2"])), want)
    full = tmp_path / "full.rrd"
    run_twin("replay", log, "--save", full, "--every", "1", check_code=0)
    assert np.array_equal(np.sort(_times(_chunks(full)["/cylinders/cyl_pitch_1/length_mm"])), t_log)
    every = tmp_path / "every.rrd"
    run_twin("replay", log, "--save", every, "--every", "7", check_code=0)
    got = np.sort(_times(_chunks(every)["/table/roll_rad"]))
    assert np.array_equal(got, np.union1d(t_log[::7], t_log[-1:]))
    assert run_twin("replay", log, "--every", "0", check_code=2).stderr.startswith("twin: error:")
    assert run_twin("replay", log, "--every", "2", "--rate", "5", check_code=2)


def test_payload_only_while_on_and_params_and_metadata(replayed):
    log, rrd = replayed
    chunks = _chunks(rrd)
    with open(log, "rb") as fh:
        reader = make_reader(fh)
        starts = sorted({m.log_time for _, _, m in reader.iter_messages(topics=["/params"])})
    assert len(starts) == 2
    events = []
    for b in chunks["/world/table/payload"]:
        t = b.column("sim_time").cast("int64").to_numpy()
        drawn = "Boxes3D:half_sizes" in b.schema.names
        events += [(int(x), drawn) for x in t]
    events.sort()
    sizes = {tuple(np.round(np.asarray(v, dtype=float).ravel(), 6)) for b in chunks["/world/table/payload"]
             if "Boxes3D:half_sizes" in b.schema.names for v in b.column("Boxes3D:half_sizes").to_pylist() if v}
    assert sizes == {(0.15, 0.15, 0.1)}   # float32 in the recording; the paper table's box at every change
    assert not events[0][1] and events[0][0] <= starts[1]          # 0 kg session: cleared
    on = [t for t, d in events if d]
    assert on and all(t > starts[1] for t in on)                     # box only in the 2500 kg session
    from twin.log.reader import read_log

    table = read_log(log).fmu("table")
    kg = table.columns["payload_kg"]
    t = np.asarray(table.times_ns)
    change = np.flatnonzero(np.diff(kg, prepend=np.nan) != 0)       # every step where the payload changes
    assert events == [(int(t[k]), bool(kg[k] > 0)) for k in change]
    assert "/run" in chunks and any("/params/" in p for p in chunks)
    text = chunks["/run"][0].column("TextDocument:text").to_pylist()[0][0]
    assert "rule.settle" in text and "run_id" in text


@pytest.mark.slow
def test_viewer_renders_the_replay(replayed, tmp_path):
    reason = viewer_unavailable()
    if reason:
        pytest.skip(f"headless Rerun viewer not available: {reason}")
    _, rrd = replayed
    png = screenshot(rrd, tmp_path / "shot.png", size="800x500")
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape[0] >= 500 and img.shape[1] >= 800
    # not blank: many distinct colours (plots, boxes, text), not one background
    colours = np.unique(img.reshape(-1, 3) // 8, axis=0)
    assert len(colours) > 200 and img.std() > 10
