"""`twin verify --recover` on real logs damaged at many offsets; `twin verify` on hostile metadata."""
import contextlib
import hashlib
import io
import json
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from twin.cli import main
from twin.log.fastreader import iter_chunk_messages, read_summary
from twin.log.mcap_log import manifest_path
from twin.log.recover import recover
from twin.log.verify import verify

from conftest import short_run_log


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def _messages(path):
    """Every message of a file with a summary: Counter of (topic, log_time, data bytes)."""
    summary = read_summary(path)
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return Counter((topics[c], t, bytes(d)) for c, t, d in iter_chunk_messages(path, summary))


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = short_run_log(tmp_path_factory.mktemp("rec"), "rec", 2)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4, "the test needs a log of several chunks"
    return path, path.read_bytes(), chunks, summary, _messages(path)


def _damage(tmp_path, data, name, flips=(), cut=None):
    d = bytearray(data if cut is None else data[:cut])
    for off in flips:
        d[off] ^= 0x5A
    p = tmp_path / f"{name}.mcap"
    p.write_bytes(bytes(d))
    return p


def _recover_ok(src, tmp_path):
    out = tmp_path / f"{src.stem}-rec.mcap"
    r = recover(src, out)
    checks = verify(out)
    assert all(c.ok for c in checks), [(c.name, c.detail) for c in checks if not c.ok]
    assert json.loads(manifest_path(out).read_text())["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    return r, out


def _where(chunks, data, name):
    first, mid, last = chunks[0], chunks[len(chunks) // 2], chunks[-1]
    return {"magic": [2], "header": [8 + 5], "first_chunk": [first.chunk_start_offset + first.chunk_length // 2],
            "first_chunk_length": [first.chunk_start_offset + 2],
            "middle_chunk": [mid.chunk_start_offset + mid.chunk_length - 10],
            "middle_chunk_and_its_indexes": [mid.chunk_start_offset + 200,
                                             mid.chunk_start_offset + mid.chunk_length + 5],
            "header_and_last_chunk": [9, last.chunk_start_offset + 100],
            "summary": [len(data) - 300]}[name]


@pytest.mark.parametrize("where", ["magic", "header", "first_chunk", "first_chunk_length", "middle_chunk",
                                   "middle_chunk_and_its_indexes", "header_and_last_chunk", "summary"])
def test_recovery_keeps_every_intact_chunk_and_reports_losses(log, tmp_path, where):
    path, data, chunks, summary, msgs = log
    flips = _where(chunks, data, where)
    hit = [ci for ci in chunks if any(ci.chunk_start_offset <= f < ci.chunk_start_offset + ci.chunk_length
                                      for f in flips)]
    r, out = _recover_ok(_damage(tmp_path, data, where, flips), tmp_path)
    assert r["chunks"] == len(chunks) - len(hit) and r["chunks_lost"] == len(hit)
    assert r["attachments"] == summary.statistics.attachment_count and not r["attachments_lost"]
    lost_msgs = Counter()
    for ci in hit:
        lost_msgs += Counter({k: n for k, n in msgs.items() if ci.message_start_time <= k[1] <= ci.message_end_time})
    got = _messages(out)
    assert got == msgs - lost_msgs  # every message of every intact chunk, byte for byte, nothing else
    per_topic = Counter()
    for (topic, _, _), n in lost_msgs.items():
        per_topic[topic] += n
    lost = {k.rsplit("[", 1)[0]: v for k, v in r["lost"].items()}
    assert {t: e["messages"] for t, e in lost.items()} == dict(per_topic)
    for ci in hit:  # the lost time ranges are those of the damaged chunks
        assert [ci.message_start_time, ci.message_end_time] in lost["/fmu/table"]["time_ranges_ns"]
    rec = next(c for c in verify(out) if c.name == "recovered")
    assert (f"{r['lost_messages']} messages lost" in rec.detail) if hit else "no messages lost" in rec.detail


def test_truncated_log_recovers_every_complete_chunk(log, tmp_path):
    path, data, chunks, summary, msgs = log
    cut = chunks[-2].chunk_start_offset + chunks[-2].chunk_length // 3
    r, out = _recover_ok(_damage(tmp_path, data, "cut", cut=cut), tmp_path)
    assert r["chunks"] == len(chunks) - 2 and r["truncated"]
    assert r["last_time_ns"] == chunks[-3].message_end_time
    rec = next(c for c in verify(out) if c.name == "recovered")
    assert "truncated" in rec.detail and f"{chunks[-3].message_end_time / 1e9:.3f} s" in rec.detail


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 0.9999), bits=st.integers(1, 255))
def test_any_flipped_byte_loses_at_most_its_own_chunk(log, tmp_path_factory, frac, bits):
    path, data, chunks, summary, msgs = log
    tmp = tmp_path_factory.mktemp("flip")
    off = int(frac * len(data))
    d = bytearray(data)
    d[off] ^= bits
    src = tmp / "f.mcap"
    src.write_bytes(bytes(d))
    r = recover(src, tmp / "r.mcap")
    hit = [ci for ci in chunks if ci.chunk_start_offset <= off < ci.chunk_start_offset + ci.chunk_length]
    keep = msgs.copy()
    for ci in hit:
        keep -= Counter({k: n for k, n in msgs.items() if ci.message_start_time <= k[1] <= ci.message_end_time})
    got = _messages(tmp / "r.mcap")
    assert not (keep - got), f"flip at {off}: intact messages lost"
    assert not (got - msgs), f"flip at {off}: messages that were never logged"
    assert r["chunks"] >= len(chunks) - len(hit)


def test_recover_never_overwrites_and_needs_a_folder(log, tmp_path):
    path, data, *_ = log
    src = tmp_path / "src.mcap"
    src.write_bytes(data)
    man = manifest_path(path)
    before = {p: p.read_bytes() for p in (path, man)}
    for target in (man, path, src, tmp_path / "no" / "such" / "dir" / "x.mcap"):
        code, _, err = _cli("verify", src if target != src else path, "--recover", target)
        assert code == 2 and "Traceback" not in err and ("never overwrites" in err or "not a folder" in err), err
    assert {p: p.read_bytes() for p in before} == before
    assert all(c.ok for c in verify(path))
    existing_manifest_only = tmp_path / "m.mcap"
    manifest_path(existing_manifest_only).write_text("{}")
    code, _, err = _cli("verify", src, "--recover", existing_manifest_only)
    assert code == 2 and not existing_manifest_only.exists()
    code, out, err = _cli("verify", src, "--recover", tmp_path / "ok.mcap")
    assert code == 1 and "no messages lost" in out  # the source has no manifest: FAILED, the copy is fine
    code, out, _ = _cli("verify", tmp_path / "ok.mcap")
    assert code == 0 and "recovered from src.mcap: no messages lost" in out
    assert not list(tmp_path.glob(".*part")) and not list(tmp_path.glob(".*tmp"))


def _tiny_mcap(path, run_end):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/fmu/table", "json", sid)
        for i in range(3):
            w.add_message(cid, log_time=i, data=b"{}", publish_time=i, sequence=i)
        w.add_metadata("artifacts", {})
        if run_end is not None:
            w.add_metadata("run_end", run_end)
        w.finish()
    return path


@pytest.mark.parametrize("run_end", [{"steps": "many"}, {"steps": "-4"}, {"steps": "1e400"}, {}, {"steps": ""}])
def test_hostile_run_end_fails_a_check_with_the_reason(tmp_path, run_end):
    p = _tiny_mcap(tmp_path / "h.mcap", run_end)
    code, out, err = _cli("verify", p)
    assert code == 1 and "Traceback" not in err and "verdict: FAILED" in out
    assert "FAIL counts" in out and "not a step count" in out


def test_manifest_that_is_a_folder_or_garbage(tmp_path):
    p = _tiny_mcap(tmp_path / "h.mcap", {"steps": "3"})
    manifest_path(p).mkdir()
    code, out, err = _cli("verify", p)
    assert code == 1 and "FAIL manifest" in out and "cannot read" in out and "Traceback" not in err
    manifest_path(p).rmdir()
    for blob in (b"[1, 2]", b'{"sha256": 5}', b"\xff\xfe", b"{"):
        manifest_path(p).write_bytes(blob)
        code, out, err = _cli("verify", p)
        assert code == 1 and "FAIL manifest" in out and "Traceback" not in err


@pytest.mark.parametrize("meta", [{"lost_messages": "x"}, {"lost_messages": "2", "lost_by_topic": "[1]"},
                                  {"lost_messages": "-1"}, {"lost_messages": "1", "lost_by_topic": '{"/fmu/table": -5}'}])
def test_hostile_recovered_metadata_fails(tmp_path, meta):
    p = tmp_path / "r.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start()
        cid = w.register_channel("/fmu/table", "json", w.register_schema("s", "jsonschema", b"{}"))
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0, sequence=0)
        w.add_metadata("recovered", meta)
        w.finish()
    assert not next(c for c in verify(p) if c.name == "recovered").ok


def test_a_recovered_log_recovered_again_keeps_its_declared_losses(log, tmp_path):
    path, data, chunks, *_ = log
    r1, out1 = _recover_ok(_damage(tmp_path, data, "mid", _where(chunks, data, "middle_chunk")), tmp_path)
    assert r1["lost_messages"] > 0
    r2, out2 = _recover_ok(out1, tmp_path)
    assert r2["lost_messages"] == 0 and _messages(out2) == _messages(out1)
    rec = next(c for c in verify(out2) if c.name == "recovered")
    assert f"{r1['lost_messages']} messages lost" in rec.detail
