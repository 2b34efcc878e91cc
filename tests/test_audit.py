"""The /moves channel, the log lifecycle and `twin audit` on one real short campaign: the audit rebuilds every
table from the raw signals and finds a tampered report, a tampered signal and a truncated log."""
import dataclasses
import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType
from mcap_protobuf.decoder import DecoderFactory

from twin.log.mcap_log import manifest_path
from twin.log.verify import recover
from twin.runner.logtools.audit import audit
from twin.runner.experiments.run import execute
from twin.runner.inputs.scenario import load_scenario

from conftest import ROOT, run_twin

# short moves, and rules other than the defaults: the audit must take them from the log
SETS = ["experiment.runs=3", "experiment.max_deg=2", "run.settle_dwell_s=0.12", "run.read_window_s=0.05"]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A short real campaign; the MCAP file is copied at the moment the analysis starts."""
    out = tmp_path_factory.mktemp("campaign")
    scenario = load_scenario(ROOT / "scenarios" / "campaign.toml", SETS)
    import twin.runner.experiments.analyze as analyze

    real = analyze.run_analysis
    snap = out / "at_analysis.mcap"

    def snapshot_then_analyse(settings, where, *table):
        logs = list(Path(where).parent.glob("*.mcap"))
        shutil.copyfile(logs[0], snap)
        return real(dataclasses.replace(settings, mc_tables=20, stroke_step_mm=4.0), where, *table)   # not audited: cheap

    with mock.patch.object(analyze, "run_analysis", snapshot_then_analyse):
        res = execute(scenario, out, progress=False)
    assert res.status == "ok", res.error
    return res, res.run_dir / f"{res.run_id}.mcap", snap, scenario


def _messages(path, topic):
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(m, d) for _, _, m, d in reader.iter_decoded_messages(topics=[topic], log_time_order=False)]


def _raw(path):
    """(channel id, sequence, log time, publish time, data) of every message, chunk by chunk (fast)."""
    import struct

    from twin.log.fastreader import decompress

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            fh.seek(ci.chunk_start_offset)
            blob = fh.read(ci.chunk_length)
            pos = 9 + 28
            (n,) = struct.unpack_from("<I", blob, pos)
            compression = blob[pos + 4:pos + 4 + n].decode()
            pos += 4 + n
            (n,) = struct.unpack_from("<Q", blob, pos)
            records = decompress(compression, blob[pos + 8:pos + 8 + n], ci.uncompressed_size)
            p = 0
            while p < len(records):
                op, ln = struct.unpack_from("<BQ", records, p)
                if op == 0x05:
                    yield struct.unpack_from("<HIQQ", records, p + 9) + (records[p + 9 + 22:p + 9 + ln],)
                p += 9 + ln


def _rewrite(src: Path, dst: Path, message_fn=None, report_fn=None) -> None:
    """Copy a log record by record with mcap's writer, changing messages or the report attachment, and write
    fresh CRCs, the report hash in run_end and a new manifest: a forgery that `twin verify` cannot see."""
    from twin.log.fastwriter import FastWriter

    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
    with open(dst, "wb") as out:
        w = FastWriter(out, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start(profile="", library="test forgery")
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for cid, c in summary.channels.items()}
        report_sha = None
        for a in attachments:
            data = a.data
            if a.name == "report.json" and report_fn is not None:
                data = report_fn(data)
            if a.name == "report.json":
                report_sha = hashlib.sha256(data).hexdigest()
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, data)
        for cid, seq, log_time, pub, data in _raw(src):
            if message_fn is not None:
                data = message_fn(summary.channels[cid].topic, log_time, data)
            w.add_message(cids[cid], log_time, data, pub, seq)
        for name, meta in metadata:
            if name == "run_end":
                meta["report_sha256"] = report_sha
            w.add_metadata(name, meta)
        w.finish()
    manifest = json.loads(manifest_path(src).read_text())
    manifest["sha256"] = hashlib.sha256(dst.read_bytes()).hexdigest()
    manifest_path(dst).write_text(json.dumps(manifest))


def test_moves_channel_matches_the_runs_rows(campaign):
    res, log, _, scenario = campaign
    moves = [d for _, d in _messages(log, "/moves")]
    kinds = [d.kind for d in moves]
    n_sessions = 2 + len(scenario.experiment["payloads_kg"]) * len(scenario.experiment["controllers"])
    assert kinds.count("session_start") == kinds.count("session_end") == n_sessions
    design = [d for d in moves if d.kind == "move" and d.experiment == "uniform_design"]
    rows = list(__import__("csv").DictReader(open(res.run_dir / "validation.csv")))
    assert len(design) == len(rows) == 3 * 2 * 3
    for d, r in zip(design, rows):
        assert d.row == int(r["run"]) and d.controller == r["controller"] and d.payload_kg == float(r["payload_kg"])
        assert d.pitch_measured_rad == float(r["pitch_measured_rad"]) and d.roll_rad == float(r["roll_rad"])
        assert d.target_pitch_rad == float(r["target_pitch_rad"])
        assert d.window_end_ns - d.window_start_ns == 49_000_000          # 50 steps of 1 ms
        assert d.settled and d.settle_time_s > 0.12
    ident = [d for d in moves if d.kind == "move" and d.experiment == "identification"]
    assert [d.layer for d in ident[:9]] == ["pitch"] * 9 and ident[9].layer == "roll"
    comp = [d for d in moves if d.kind == "move" and d.controller == "compensated"][0]
    fitted = json.loads((res.run_dir / "report.json").read_text())["identified"]["delta_r4_mm"]
    assert dict(zip(comp.controller_parameter_names, comp.controller_parameter_values))["delta_r4_mm"] == fitted
    assert sum(d.experiment == "return_to_level" for d in moves) == len(design)


def test_event_and_move_sequence_is_the_step_they_belong_to(campaign):
    _, log, _, _ = campaign
    with open(log, "rb") as fh:
        topic = {cid: c.topic for cid, c in make_reader(fh).get_summary().channels.items()}
    step_of, others = {}, []
    for cid, seq, log_time, _, _ in _raw(log):
        if topic[cid] == "/fmu/table":
            step_of[log_time] = seq
        elif topic[cid] in ("/events", "/moves"):
            others.append((topic[cid], seq, log_time))
    assert {t for t, _, _ in others} == {"/events", "/moves"}
    assert all(seq == step_of[t] for _, seq, t in others)


def test_log_is_complete_before_the_analysis_and_ends_with_the_report(campaign):
    res, log, snap, _ = campaign
    # killed during the analysis: every message of the simulation is already on disk
    rec = recover(snap, snap.with_name("recovered.mcap"))
    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert rec["messages"] == summary.statistics.message_count
    report = (res.run_dir / "report.json").read_bytes()
    with open(log, "rb") as fh:
        reader = make_reader(fh)
        att = {a.name: a.data for a in reader.iter_attachments()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert att["report.json"] == report
    sha = hashlib.sha256(report).hexdigest()
    manifest = json.loads(manifest_path(log).read_text())
    assert meta["run_end"]["report_sha256"] == sha == manifest["report_sha256"]
    assert manifest["wall_clock_s"] > 0
    assert json.loads(meta["parameters"]["experiment.payloads_kg"]) == [0.0, 2500.0]   # JSON, not Python reprs
    assert "rule.settle" in meta["run"] and "rule.validation_runs" in meta["run"]


def test_audit_rebuilds_every_table(campaign):
    _, log, _, _ = campaign
    proc = run_twin("audit", log, "--json", check_code=0)
    out = json.loads(proc.stdout)
    assert out["ok"] and out["verified"]
    for name in ("identified", "identified_paper_model", "identified_load_model", "validation",
                 "validation_true_pose", "reductions", "load_sensitivity", "design"):
        assert out["tables"][name]["ok"] and out["tables"][name]["numbers"] > 0, name
        assert out["tables"][name]["max_rel_diff"] <= 1e-12, name


def test_audit_finds_a_tampered_report(campaign, tmp_path):
    _, log, _, _ = campaign
    forged = tmp_path / "forged.mcap"

    def better(data):
        r = json.loads(data)
        r["validation"][2]["mean_abs_error_percent"] *= 0.5      # a nicer compensated result
        return json.dumps(r, indent=2).encode()

    _rewrite(log, forged, report_fn=better)
    out = audit(forged)
    assert out["verified"] and not out["ok"]
    assert not out["tables"]["validation"]["ok"] and out["tables"]["identified"]["ok"]
    assert "validation[2].mean_abs_error_percent" in out["tables"]["validation"]["where"]


def test_audit_finds_a_tampered_signal(campaign, tmp_path):
    _, log, _, _ = campaign
    design = [d for _, d in _messages(log, "/moves") if d.kind == "move" and d.experiment == "uniform_design"]
    at = design[3].window_end_ns

    with open(log, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, table in reader.iter_decoded_messages(topics=["/fmu/table"]):
            cls = type(table)
            break
    hit = []

    def nudge(topic, log_time, data):
        if topic == "/fmu/table" and log_time == at:
            msg = cls.FromString(data)
            msg.pitch_measured_rad += 1e-5
            hit.append(log_time)
            return msg.SerializeToString()
        return data

    forged = tmp_path / "signal.mcap"
    _rewrite(log, forged, message_fn=nudge)
    out = audit(forged)
    assert hit and out["verified"] and not out["ok"] and not out["tables"]["validation"]["ok"]
    assert out["tables"]["identified"]["ok"]       # only the validation move was touched


def test_audit_refuses_a_truncated_log(campaign, tmp_path):
    _, log, _, _ = campaign
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    proc = run_twin("audit", cut, check_code=1)
    assert "FAIL verify" in proc.stdout and "MISMATCH" in proc.stdout
    assert "Traceback" not in proc.stderr
    assert run_twin("audit", tmp_path / "nope.mcap", check_code=2).stderr.startswith("twin: error:")


README_SNIPPET = re.compile(r"<!-- moves-example -->\s*```python\n(.*?)```", re.S)


def test_docs_moves_example_runs(campaign):
    res, log, _, _ = campaign
    code = README_SNIPPET.search((ROOT / "docs" / "logs.md").read_text(encoding="utf-8")).group(1)
    assert 'LOG = "logs/' in code
    code = re.sub(r'LOG = ".*?"', f"LOG = {str(log)!r}", code, count=1)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    rows = list(__import__("csv").DictReader(open(res.run_dir / "validation.csv")))
    assert len(lines) == len(rows)
    first = lines[0].split()
    assert first[1] == rows[0]["controller"] and float(first[-1]) == pytest.approx(
        np.degrees(float(rows[0]["pitch_measured_rad"])), rel=1e-9)


def test_audit_of_an_identification_run(tmp_path):
    scenario = load_scenario(ROOT / "scenarios" / "identification.toml", ["experiment.max_deg=1"])
    res = execute(scenario, tmp_path, progress=False)
    assert res.status == "ok", res.error
    out = audit(res.run_dir / f"{res.run_id}.mcap")
    assert out["ok"], out
    assert set(out["tables"]) == {"identified", "identified_paper_model"}
    assert out["tables"]["identified"]["numbers"] > 10
