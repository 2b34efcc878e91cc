"""Hostile inputs as classes: one test per class, each on real files damaged by editing their bytes.

a. a chunk whose CRC fails is never read, by any reader of a log (what is lost is named);
b. every walk of a file stops at the first invalid record (MCAP magic + 2 GB of sparse zeros answers at once);
c. paths and messages survive a non-UTF-8 locale (the real CLI in a subprocess);
d. a foreign message encoding or schema is refused naming topic and encoding;
e. verify names the damaged record and still reads an intact summary and footer;
f. files a user hands over are bounded before work, refuse duplicated columns, and the bootstrap's memory is
   bounded.
"""
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from twin.log.fastreader import iter_chunk_messages, read_summary
from twin.log.reader import read_log

from twin.cli import main

from conftest import ROOT, short_run_log, short_trajectory


class _Res:
    def __init__(self, code, out, err):
        self.returncode, self.stdout, self.stderr = code, out, err


def _cli(*args, check_code=None):
    """The CLI in this process (as conftest.run_twin, without the interpreter start-up)."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    if check_code is not None:
        assert code == check_code, (code, out.getvalue()[-2000:], err.getvalue()[-2000:])
    return _Res(code, out.getvalue(), err.getvalue())



@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = short_run_log(tmp_path_factory.mktemp("hostile"), "hostile", 3)
    summary = read_summary(path)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3, "the test needs a log of several chunks"
    return path, path.read_bytes(), chunks, summary


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(bytes(data))
    return p


def _crc_damaged(data, chunks, k):
    """The log with chunk k's data changed so that it still decompresses (to other bytes): a CRC mismatch
    only. Found by flipping bytes of the compressed data until one decompresses; falls back to the CRC field."""
    import zstandard

    ci = chunks[k]
    base = ci.chunk_start_offset + 9
    (n,) = struct.unpack_from("<I", data, base + 32)
    start = base + 36 + n + 8
    end = ci.chunk_start_offset + ci.chunk_length
    size = ci.uncompressed_size
    for off in range(start + (end - start) // 2, end - 16, 7):
        d = bytearray(data)
        d[off] ^= 0x01
        try:
            out = zstandard.ZstdDecompressor().decompress(bytes(d[start:end]), max_output_size=size)
        except zstandard.ZstdError:
            continue
        if len(out) == size and out != zstandard.ZstdDecompressor().decompress(data[start:end],
                                                                                max_output_size=size):
            return d, "CRC mismatch"
    d = bytearray(data)
    d[base + 24] ^= 0xFF   # the stored CRC itself
    return d, "CRC mismatch"


def test_a_damaged_chunk_is_never_read_by_any_reader(log, tmp_path):
    path, data, chunks, summary = log
    k = len(chunks) // 2
    bad, _ = _crc_damaged(data, chunks, k)
    p = _write(tmp_path, "crc.mcap", bad)
    ci = chunks[k]
    # what the chunk held, from the intact log: the loss every reader must name
    lost = {}
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    for cid, t, _d in iter_chunk_messages(path, summary):
        if ci.message_start_time <= t <= ci.message_end_time:
            lost[topics[cid]] = lost.get(topics[cid], 0) + 1
    total = sum(lost.values())
    assert total > 0
    commands = [("replay", p, "--save", tmp_path / "r.rrd"), ("identify", p), ("shadow", p),
                ("shadow", "--export-record", p, tmp_path / "rec.csv")]
    for cmd in commands:
        res = _cli(*cmd)
        assert res.returncode == 2, (cmd, res.returncode, res.stderr[-1500:])
        err = res.stderr
        assert "internal error" not in err and "Traceback" not in err, (cmd, err)
        assert f"chunk {k + 1} of {len(chunks)}" in err and f"byte {ci.chunk_start_offset}" in err, (cmd, err)
        assert "CRC mismatch" in err or "does not decompress" in err, (cmd, err)
        assert f"{total} messages lost" in err, (cmd, err)
        assert f"/fmu/table {lost['/fmu/table']}" in err, (cmd, err)
        assert f"{ci.message_start_time / 1e9:.3f}" in err
    assert not (tmp_path / "r.rrd").exists() and not list(tmp_path.glob("*.tmp")), "nothing written from it"
    assert not (tmp_path / "rec.csv").exists()
    # the library readers too
    from twin.log.fastreader import DamagedLog
    with pytest.raises(DamagedLog, match=f"chunk {k + 1} of {len(chunks)}"):
        read_log(p)
    # audit refuses through verify, naming the chunk
    res = _cli("audit", p)
    assert res.returncode == 1 and f"chunk {k + 1}" in res.stdout, res.stdout[-2000:]
    # and the recovered file reads, declaring the loss
    out = tmp_path / "rec.mcap"
    _cli("verify", p, "--recover", out)
    log2 = read_log(out)
    assert len(log2.fmu("table").times_ns) == len(read_log(path).fmu("table").times_ns) - lost["/fmu/table"]


def test_other_damaged_records_are_refused_too(log, tmp_path):
    """Other instances of the class: the chunk's uncompressed size lied about; a byte of a metadata record
    (outside every chunk: caught by the data-section CRC); a byte of the summary (its CRC)."""
    path, data, chunks, summary = log
    ci = chunks[0]
    d = bytearray(data)
    struct.pack_into("<Q", d, ci.chunk_start_offset + 9 + 16, 1 << 40)   # uncompressed_size: 1 TiB
    res = _cli("replay", _write(tmp_path, "size.mcap", d), "--save", tmp_path / "s.rrd")
    assert res.returncode == 2 and "chunk 1 of" in res.stderr and "MiB a chunk may hold" in res.stderr, res.stderr
    assert not (tmp_path / "s.rrd").exists()
    d = bytearray(data)
    at = d.index(b"run.read_window_s")
    d[at + len("run.read_window_s") + 6] ^= 0x01     # inside the value that identify uses
    meta = _write(tmp_path, "meta.mcap", d)
    for cmd in [("identify", meta), ("replay", meta, "--save", tmp_path / "m.rrd")]:
        res = _cli(*cmd)
        assert res.returncode == 2 and "data section CRC mismatch" in res.stderr and \
            "outside them (metadata" in res.stderr, (cmd, res.stderr)
    d = bytearray(data)
    d[len(d) - 200] ^= 0x01                            # the summary (statistics, indexes)
    res = _cli("identify", _write(tmp_path, "summary.mcap", d))
    assert res.returncode == 2 and "summary CRC mismatch" in res.stderr, res.stderr


# -- d. foreign encodings ----------------------------------------------------------------------------------
def _reencode(src, dst, encoding="json", schema_name=None, topics=None):
    """The log's messages rewritten: channels of ``topics`` (all when None) as JSON (or, with ``schema_name``,
    protobuf under another schema name); metadata copied."""
    log = read_log(src)
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = list(reader.iter_metadata())
    with open(dst, "wb") as fh:
        w = Writer(fh)
        w.start()
        ids = {}
        for cid, ch in summary.channels.items():
            sch = summary.schemas[ch.schema_id]
            change = topics is None or ch.topic in topics
            if change and schema_name is None:
                sid = w.register_schema(sch.name, "jsonschema", b"{}")
                ids[cid] = (w.register_channel(ch.topic, encoding, sid), True)
            else:
                sid = w.register_schema(schema_name if change else sch.name, "protobuf", sch.data)
                ids[cid] = (w.register_channel(ch.topic, "protobuf", sid), False)
        raw = {}
        for cid, t, d in iter_chunk_messages(src, summary):
            raw.setdefault(cid, []).append((t, d))
        for cid, rows in raw.items():
            new, as_json = ids[cid]
            ch = log.channels[cid]
            for i, (t, d) in enumerate(rows):
                if as_json:
                    body = ({k: float(v[i]) for k, v in ch.columns.items()} if ch.columns else
                            {"index": i})
                    d = json.dumps(body).encode()
                w.add_message(new, log_time=t, data=d, publish_time=t, sequence=i)
        for m in meta:
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return dst


def test_a_foreign_encoding_is_refused_naming_topic_and_encoding(log, tmp_path):
    path = log[0]
    js = _reencode(path, tmp_path / "json.mcap")
    for cmd in [("identify", js), ("shadow", "--export-record", js, tmp_path / "r.csv"),
                ("replay", js, "--save", tmp_path / "j.rrd")]:
        res = _cli(*cmd)
        assert res.returncode == 2, (cmd, res.returncode, res.stderr)
        assert "internal error" not in res.stderr
        assert re.search(r"topic /\S+: message encoding 'json'", res.stderr), (cmd, res.stderr)
    # only one channel foreign: named
    one = _reencode(path, tmp_path / "one.mcap", topics={"/fmu/cyl_roll_2"})
    res = _cli("identify", one)
    assert res.returncode == 2 and "topic /fmu/cyl_roll_2: message encoding 'json'" in res.stderr, res.stderr
    # the twin's topics under another schema name
    other = _reencode(path, tmp_path / "other.mcap", schema_name="acme.Table", topics={"/fmu/table"})
    res = _cli("identify", other)
    assert res.returncode == 2 and "topic /fmu/table: schema 'acme.Table', expected 'hltst.fmu.SwingTable'" \
        in res.stderr, res.stderr


def test_shadow_requires_the_table_record_schema(log, tmp_path):
    path = log[0]
    rec = tmp_path / "rec.mcap"
    _cli("shadow", "--export-record", path, rec, "--rate", 100, check_code=0)
    js = _reencode(rec, tmp_path / "rec_json.mcap")
    res = _cli("shadow", js, "--no-log")
    assert res.returncode == 2 and "topic /record: message encoding 'json'" in res.stderr, res.stderr
    foreign = _reencode(rec, tmp_path / "rec_foreign.mcap", schema_name="acme.Sample")
    res = _cli("shadow", foreign, "--no-log")
    assert res.returncode == 2 and "topic /record: schema 'acme.Sample', expected 'hltst.TableRecord'" \
        in res.stderr, res.stderr


# -- b. bounded walks ------------------------------------------------------------------------------------------
def test_every_walk_stops_at_the_first_invalid_record(log, tmp_path):
    from twin.log.verify import scan, verify

    z = tmp_path / "zeros.mcap"
    with open(z, "wb") as fh:
        fh.write(b"\x89MCAP0\r\n")
        fh.truncate(2 << 30)            # 2 GiB, sparse: nothing but zeros after the magic
    t0 = time.perf_counter()
    checks = verify(z)
    dt = time.perf_counter() - t0
    assert dt < 0.5, f"verify of magic + 2 GiB of zeros took {dt:.2f} s"
    records = next(c for c in checks if c.name == "records")
    assert not records.ok and "at byte 8" in records.detail and "opcode 0" in records.detail
    for cmd in [("verify", z), ("replay", z, "--save", tmp_path / "z.rrd"), ("identify", z), ("shadow", z)]:
        t0 = time.perf_counter()
        res = _cli(*cmd)
        assert res.returncode in (1, 2) and "internal error" not in res.stderr, (cmd, res.stderr)
        assert time.perf_counter() - t0 < 30, cmd
    # a footer whose summary is 2 GiB of zeros (no summary CRC): refused at the summary's first record
    zs = tmp_path / "zero_summary.mcap"
    with open(zs, "wb") as fh:
        fh.write(b"\x89MCAP0\r\n")
        fh.seek(2 << 30)
        fh.write(struct.pack("<BQQQI", 0x02, 20, 8, 0, 0) + b"\x89MCAP0\r\n")
    from twin.log.fastreader import readable
    t0 = time.perf_counter()
    assert "opcode 0" in readable(zs)
    assert time.perf_counter() - t0 < 0.5
    res = _cli("replay", zs, "--save", tmp_path / "zs.rrd")
    assert res.returncode == 2 and "summary section does not read" in res.stderr, res.stderr
    # a record whose length runs past the file's end stops the walk there, at once
    path, data, chunks, _ = log
    ci = chunks[1]
    d = bytearray(data)
    struct.pack_into("<Q", d, ci.chunk_start_offset + 1, 1 << 62)
    s = scan(_write(tmp_path, "long.mcap", d))
    assert s.stopped_at == ci.chunk_start_offset and "runs past the end of the file" in s.error
    # opcode 0 in the middle of the data section (a zeroed page)
    d = bytearray(data)
    d[ci.chunk_start_offset:ci.chunk_start_offset + 4096] = bytes(4096)
    s = scan(_write(tmp_path, "page.mcap", d))
    assert s.stopped_at == ci.chunk_start_offset and "opcode 0" in s.error


# -- e. verify names the damaged record and reads what is intact -------------------------------------------------
def test_verify_names_the_damaged_chunk_and_reads_the_intact_summary(log, tmp_path):
    from twin.log.verify import verify

    path, data, chunks, summary = log
    k = 1
    bad, _ = _crc_damaged(data, chunks, k)
    checks = {c.name: c for c in verify(_write(tmp_path, "one_bad.mcap", bad))}
    ci = chunks[k]
    assert not checks["records"].ok
    assert f"chunk {k + 1} at byte {ci.chunk_start_offset}: CRC mismatch" in checks["records"].detail \
        or f"chunk {k + 1} at byte {ci.chunk_start_offset}: does not decompress" in checks["records"].detail
    assert f"{len(chunks) - 1} of {len(chunks)} chunks intact" in checks["records"].detail
    assert checks["summary"].ok and "summary CRC matches" in checks["summary"].detail, checks["summary"].detail
    assert not checks["counts"].ok      # the lost chunk's messages are missing, and said so
    # a damaged record header: the walk stops there, the footer and summary are read from the end, and every
    # chunk the index lists after it is still read
    d = bytearray(data)
    struct.pack_into("<Q", d, ci.chunk_start_offset + 1, len(data) * 3)
    res = _cli("verify", _write(tmp_path, "header.mcap", d), "--json")
    assert res.returncode == 1
    got = {c["name"]: c for c in json.loads(res.stdout)["checks"]}
    assert f"stopped at byte {ci.chunk_start_offset}" in got["records"]["detail"]
    assert "footer and summary at the end are intact" in got["records"]["detail"]
    assert f"{len(chunks) - 1} of {len(chunks)} chunks intact" in got["records"]["detail"], got["records"]["detail"]
    assert got["summary"]["ok"] and "read from the end" in got["summary"]["detail"]


# -- c. a non-UTF-8 locale -----------------------------------------------------------------------------------
def _c_locale_twin(*args, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONIOENCODING", "LANG", "LANGUAGE") and
           not k.startswith("LC_")}
    env.update(LC_ALL="C", PYTHONUTF8="0", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "twin.cli", *map(str, args)], capture_output=True, cwd=cwd,
                          env=env, timeout=300)
    return proc.returncode, proc.stdout.decode("utf-8", "replace"), proc.stderr.decode("utf-8", "replace")


def test_paths_and_messages_survive_a_non_utf8_locale(log, tmp_path):
    path, data, chunks, _ = log
    name = "prüfung-τ"
    (tmp_path / "logs").mkdir()
    shutil.copy(path, tmp_path / "in.mcap")
    bad, _ = _crc_damaged(data, chunks, 1)
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    scen = tmp_path / "s.toml"
    scen.write_text(short_trajectory("hostile", 3).replace("hold_s = 3.2", "hold_s = 0.6").replace("[0.5, -1.5, 1.5]", "[0.2, -0.5, 0.5]"))
    out = f"logs/{name}"
    steps = [(("run", scen, "--out", out), 0), (("replay", "in.mcap", "--save", f"{out}/r.rrd"), 0),
             (("identify", ROOT / "tests" / "data" / "identification_experiments.csv", "--out", f"{out}/id"), 0),
             (("shadow", "--export-record", "in.mcap", f"{out}/rec.csv", "--rate", 100), 0),
             (("shadow", f"{out}/rec.csv", "--out", f"{out}/sh"), 0), (("--help",), 0),
             (("fmu", "build", "--out", f"{out}/fmu"), 0),
             (("validate", _measured(tmp_path, 12), "--out", f"{out}/val", "--bootstrap", 20), 0),
             (("verify", f"{out}/missing-ü.mcap"), 2), (("verify", "bad.mcap"), 1)]
    for step, want in steps:
        code, so, se = _c_locale_twin(*step, cwd=tmp_path)
        assert "UnicodeEncodeError" not in se + so and "internal error" not in se, (step, se[-2000:])
        assert code == want, (step, code, se[-1500:])
    assert "\\u2013" in so or "\\u2026" in so      # what ASCII cannot hold comes out as a backslash escape
    assert f"{out}/missing-ü.mcap" in _c_locale_twin("verify", f"{out}/missing-ü.mcap", cwd=tmp_path)[2]
    folder = tmp_path / "logs" / name
    run_log = next(folder.glob("hostile-*/*.mcap"))
    # every text written names the folder as text (UTF-8), never as surrogate escapes
    for f in list(folder.rglob("*.json")):
        raw = f.read_bytes()
        assert b"\\udc" not in raw, f
    with open(folder / "sh" / "shadow.mcap", "rb") as fh:
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    assert any(name in v for rec in meta.values() for v in rec.values()), meta.get("run")
    assert (folder / "r.rrd").stat().st_size > 0 and (folder / "sh" / "shadow.rrd").exists()
    assert not list(folder.glob(".replay-*"))
    assert sorted(p.name for p in (folder / "fmu").glob("*.*[pu]")) == [
        "Compensator.fmu", "HLTST.fmu", "HLTST.ssp", "HydraulicCylinder.fmu", "SwingTable.fmu"]
    assert json.loads((folder / "val" / "validation.json").read_text(encoding="utf-8"))["rows"] == 48
    assert read_log(run_log).fmu("table") is not None


# -- f. files a user hands over ------------------------------------------------------------------------------
MEASURED_HEADER = ["controller", "payload_kg", "target_pitch_deg", "target_roll_deg", "measured_pitch_deg",
                   "measured_roll_deg"]


def _measured(tmp_path, n, name="m.csv", header=MEASURED_HEADER, seed=0):
    import numpy as np

    rng = np.random.default_rng(seed)
    t = rng.uniform(-5, 5, (n, 2))
    lines = [",".join(header)]
    for payload in (0, 2500):
        for ctrl, gain in (("linear", 1.02), ("compensated", 1.002)):
            m = t * gain + rng.normal(0, 0.003, t.shape)
            for (a, b), (c, d) in zip(t, m):
                cells = [ctrl, str(payload), f"{a:.6f}", f"{b:.6f}", f"{c:.6f}", f"{d:.6f}"]
                lines.append(",".join(cells + cells[4:5] * (len(header) - 6)))
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_user_files_are_bounded_before_work_and_refuse_duplicated_columns(log, tmp_path, monkeypatch):
    from twin.runner.inputs.scenario import LIMITS, Limit

    # a duplicated column: named, with both positions, in every file a user hands over
    dup = _measured(tmp_path, 5, "dup.csv", MEASURED_HEADER + ["measured_pitch_deg"])
    res = _cli("validate", dup)
    assert res.returncode == 2 and "column 'measured_pitch_deg' given more than once (columns 5 and 7)" \
        in res.stderr, res.stderr
    rec = tmp_path / "rec.csv"
    _cli("shadow", "--export-record", log[0], rec, "--rate", 100, check_code=0)
    lines = rec.read_text().splitlines()
    head = lines[0].split(",")
    dup_rec = tmp_path / "dup_rec.csv"
    dup_rec.write_text("\n".join([lines[0] + ",payload_kg"] + [ln + "," + ln.split(",")[5] for ln in lines[1:]]))
    res = _cli("shadow", dup_rec, "--no-log")
    assert res.returncode == 2 and f"column 'payload_kg' given more than once (columns {head.index('payload_kg') + 1}" \
        f" and {len(head) + 1})" in res.stderr, res.stderr
    (tmp_path / "dup_targets.csv").write_text("pitch_deg,roll_deg,pitch_deg\n1,1,2\n")
    res = _cli("commands", "--targets", tmp_path / "dup_targets.csv")
    assert res.returncode == 2 and "column 'pitch_deg' given more than once (columns 1 and 3)" in res.stderr
    # size bounds: checked on the file's size, before a byte is read (sparse files: instant)
    for cmd, key, name in [("validate", "validate: measured poses file", "big.csv"),
                           ("shadow", "shadow: record file", "big_rec.csv"),
                           ("shadow", "shadow: record file", "big_rec.mcap"),
                           ("identify", "identify / shadow: MCAP file", "big_log.mcap"),
                           ("commands", "commands: targets file", "big_targets.csv")]:
        big = tmp_path / name
        with open(big, "wb") as fh:
            fh.write(b"\x89MCAP0\r\n" if name.endswith(".mcap") else b"controller,")
            fh.truncate(LIMITS[key].hi + 1)
        t0 = time.perf_counter()
        res = _cli(*([cmd, "--targets", big] if cmd == "commands" else [cmd, big]),
                   *(["--no-log"] if cmd == "shadow" else []))
        assert time.perf_counter() - t0 < 2.0
        assert res.returncode == 2 and f"{LIMITS[key].hi + 1} bytes" in res.stderr and \
            f"at most {LIMITS[key].hi} bytes" in res.stderr, (cmd, res.stderr)
    # many groups: every distinct controller or payload is a bootstrap group and a figure series
    rows = [",".join(MEASURED_HEADER)] + [f"c{i},{i % 3},1,1,1.01,1.01" for i in range(40)]
    (tmp_path / "ctrl.csv").write_text("\n".join(rows))
    res = _cli("validate", tmp_path / "ctrl.csv")
    assert res.returncode == 2 and "ctrl.csv:12: controller: 'c10' is controller number 11" in res.stderr, res.stderr
    rows = [",".join(MEASURED_HEADER)] + [f"c{i % 3},{i},1,1,1.01,1.01" for i in range(40)]
    (tmp_path / "pay.csv").write_text("\n".join(rows))
    res = _cli("validate", tmp_path / "pay.csv")
    assert res.returncode == 2 and "pay.csv:22: payload_kg: 20.0 is payload number 21" in res.stderr, res.stderr
    # row bounds: counted while reading, refused at the first row beyond (bounds made small here)
    monkeypatch.setitem(LIMITS, "validate: measured poses rows", Limit(1, 30, "rows"))
    res = _cli("validate", _measured(tmp_path, 10))          # 4 × 10 rows
    assert res.returncode == 2 and "m.csv:32: more than 30 data rows" in res.stderr, res.stderr
    monkeypatch.setitem(LIMITS, "shadow: record samples", Limit(2, 100, "samples"))
    res = _cli("shadow", rec, "--no-log")
    assert res.returncode == 2 and "more than 100 data rows" in res.stderr, res.stderr
    mrec = tmp_path / "rec.mcap"
    monkeypatch.undo()
    _cli("shadow", "--export-record", log[0], mrec, "--rate", 100, check_code=0)
    monkeypatch.setitem(LIMITS, "shadow: record samples", Limit(2, 100, "samples"))
    res = _cli("shadow", mrec, "--no-log")
    assert res.returncode == 2 and f"/record holds {len(lines) - 1} messages" in res.stderr and \
        "at most 100" in res.stderr, res.stderr
    monkeypatch.setitem(LIMITS, "identify / shadow: MCAP messages", Limit(0, 1000, "messages"))
    res = _cli("identify", log[0])
    assert res.returncode == 2 and "may hold at most 1000" in res.stderr, res.stderr


def test_the_bootstrap_memory_does_not_grow_with_the_file(tmp_path, monkeypatch):
    import tracemalloc

    import numpy as np

    import twin.runner.field.validate as validate

    rows = validate.load_measured_csv(_measured(tmp_path, 20_000))     # 80 000 poses, 4 groups
    tracemalloc.start()
    res = validate.run_validate(rows, replicates=200, seed=4)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # one replicates × poses draw would be 200 × 20 000 × 8 B = 32 MB per array, ~10 arrays at once
    assert peak < 40e6, f"bootstrap peak {peak / 1e6:.0f} MB"   # blocks: ~21 MB here; one draw: ~70 MB or more
    # the blocks give exactly what one draw of all replicates gives
    monkeypatch.setattr(validate, "BLOCK_VALUES", 1 << 40)
    whole = validate.run_validate(rows, replicates=200, seed=4)
    assert json.dumps(res, sort_keys=True) == json.dumps(whole, sort_keys=True)
    assert all(m["ci95"]["mean_abs_error_percent"] is not None for m in res["validation"])
    assert np.isfinite(res["validation"][0]["ci95"]["rmse_rad"]).all()
