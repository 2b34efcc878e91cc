"""A campaign log read with Foxglove's TypeScript reader (``@mcap/core`` 2.2.2's ``McapIndexedReader``, the reader
behind Foxglove and Lichtblick) through Node: every message, per-channel counts equal to the summary's statistics,
a topic + time-window read and reverse reads, all with the messages a Python walk of the chunks finds.

The npm packages are pinned by ``tests/ts_reader/package-lock.json``; ``scripts/install.sh`` installs them with
``npm ci`` when npm exists, else the test does. Skipped (with the reason) only where Node is missing.
"""
import hashlib
import io
import json
import shutil
import struct
import subprocess

import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType

from twin.log.fastwriter import FastWriter, StepBlock

from conftest import ROOT

TS = ROOT / "tests" / "ts_reader"
MASK = (1 << 64) - 1


def _installed() -> bool:
    """The packages of the lock file are in node_modules, at the locked versions."""
    lock = json.loads((TS / "package-lock.json").read_text())["packages"]
    for key, entry in lock.items():
        if not key:
            continue
        pkg = TS / key / "package.json"
        if not pkg.is_file() or json.loads(pkg.read_text()).get("version") != entry["version"]:
            return False
    return True


@pytest.fixture(scope="module")
def node():
    exe = shutil.which("node")
    if exe is None:
        pytest.skip("Node.js is not installed (node not on PATH): Foxglove's TypeScript reader cannot run")
    if not _installed():
        npm = shutil.which("npm")
        assert npm is not None, "node is installed but npm is not: cannot install tests/ts_reader's packages"
        proc = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=TS,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, f"npm ci in {TS} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        assert _installed(), "npm ci did not install the locked versions"
    return exe


def _read_ts(node, path, query=None):
    args = [node, str(TS / "read_log.js"), str(path)] + ([json.dumps(query)] if query else [])
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


def _digest(log_time: int, sequence: int, data: bytes) -> int:
    """read_log.js's per-message digest: first 8 bytes (LE) of SHA-256(log time u64 LE || sequence u32 LE || data)."""
    return int.from_bytes(hashlib.sha256(struct.pack("<QI", log_time, sequence) + data).digest()[:8], "little")


def _python_messages(path):
    """(channel id, log time, sequence, data) of every message, walking each chunk of the summary's chunk index
    (independent of the TypeScript reader and of message indexes)."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        out = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            fh.seek(ci.chunk_start_offset)
            blob = fh.read(ci.chunk_length)
            assert blob[0] == 0x06
            pos = 9 + 28   # start, end times, uncompressed size (u64), uncompressed CRC (u32)
            (n,) = struct.unpack_from("<I", blob, pos)
            compression = blob[pos + 4:pos + 4 + n].decode()
            pos += 4 + n
            (n,) = struct.unpack_from("<Q", blob, pos)
            data = blob[pos + 8:pos + 8 + n]
            if compression == "zstd":
                data = zstandard.ZstdDecompressor().decompress(data, max_output_size=ci.uncompressed_size)
            p = 0
            while p < len(data):
                op, ln = struct.unpack_from("<BQ", data, p)
                if op == 0x05:
                    ch, seq, log_time, _pub = struct.unpack_from("<HIQQ", data, p + 9)
                    out.append((ch, log_time, seq, bytes(data[p + 9 + 22:p + 9 + ln])))
                p += 9 + ln
    return summary, out


def _expected(messages) -> dict:
    channels = {}
    for ch, t, seq, data in messages:
        e = channels.setdefault(str(ch), {"count": 0, "digest": 0})
        e["count"] += 1
        e["digest"] = (e["digest"] + _digest(t, seq, data)) & MASK
    return {ch: {"count": e["count"], "digest": str(e["digest"])} for ch, e in channels.items()}


@pytest.fixture(scope="module")
def campaign_log(reduced_campaign):
    """The log of the session's reduced campaign (conftest.reduced_campaign), read only."""
    res, out = reduced_campaign
    path = out / res["run_id"] / f"{res['run_id']}.mcap"
    summary, messages = _python_messages(path)
    return path, summary, messages


def test_campaign_log_reads_in_foxglove_typescript_reader(node, campaign_log):
    path, summary, messages = campaign_log
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    table = next(cid for cid, t in topics.items() if t == "/fmu/table")
    moves = next(cid for cid, t in topics.items() if t == "/moves")
    # a window over several chunks, its bounds at the times of /fmu/table messages inside chunks (inclusive)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4, "the test needs a log of several chunks"
    times = sorted({t for ch, t, _, _ in messages if ch == table})
    lo = chunks[1].message_start_time + (chunks[1].message_end_time - chunks[1].message_start_time) // 3
    hi = chunks[-2].message_start_time + (chunks[-2].message_end_time - chunks[-2].message_start_time) // 2
    start = next(t for t in times if t >= lo)
    end = max(t for t in times if t <= hi)
    query = {"topics": ["/fmu/table", "/moves"], "start": str(start), "end": str(end)}

    proc = _read_ts(node, path, query)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout)
    assert got["library"] == "2.2.2"
    assert got["chunks"] == got["chunksWithMessageIndexes"] == len(summary.chunk_indexes)
    assert {int(k): v for k, v in got["channels"].items()} == topics

    # every message, and per channel the summary's statistics
    stats = summary.statistics
    assert got["statistics"]["messageCount"] == stats.message_count == len(messages)
    assert {int(k): v for k, v in got["statistics"]["channelMessageCounts"].items()} == dict(
        stats.channel_message_counts)
    expected = _expected(messages)
    for read in ("full", "reverse"):
        r = got[read]
        assert r["ordered"], f"{read}: log times out of order"
        assert r["count"] == stats.message_count, read
        assert {int(k): v["count"] for k, v in r["channels"].items()} == dict(stats.channel_message_counts), read
        assert r["channels"] == expected, read

    # topic + time window, forwards and in reverse
    inside = [m for m in messages if m[0] in (table, moves) and start <= m[1] <= end]
    assert sum(1 for m in inside if m[0] == moves) > 0 and len({m[1] for m in inside}) > 1000
    want = _expected(inside)
    for read in ("window", "windowReverse"):
        r = got[read]
        assert r["ordered"], f"{read}: log times out of order"
        assert r["count"] == len(inside), read
        assert r["channels"] == want, read


def _small_log(index_types) -> bytes:
    """A few chunks of the logger's batched path (``add_rows``) and single messages."""
    b = io.BytesIO()
    w = FastWriter(b, chunk_size=4096, compression=CompressionType.ZSTD, index_types=index_types,
                   enable_crcs=True, enable_data_crcs=True)
    w.start()
    sid = w.register_schema("x", "protobuf", b"")
    chans = [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(3)]
    block = StepBlock(chans[:2], [(bytes(18), [1, 10]), (bytes(9), [1])])
    import numpy as np

    rng = np.random.default_rng(3)
    for batch in range(12):
        k = 40
        times = [(batch * k + i) * 1_000_000 for i in range(k)]
        rows = rng.standard_normal((k, 3))
        filled = block.fill_rows(rows, times, list(range(batch * k, batch * k + k)))
        w.add_rows(block, filled, times, list(range(batch * k, batch * k + k)))
        w.add_message(chans[2], times[-1], b"event", times[-1], batch * k + k - 1)
    w.finish()
    return b.getvalue()


def test_typescript_reader_needs_the_message_indexes(node, tmp_path):
    """The same small log with and without message indexes: Foxglove's reader reads the first and refuses the
    second (what Foxglove did with the logs before they carried message indexes)."""
    with_idx, without = tmp_path / "with.mcap", tmp_path / "without.mcap"
    with_idx.write_bytes(_small_log(IndexType.ALL))
    without.write_bytes(_small_log(IndexType.ALL & ~IndexType.MESSAGE))
    ok = _read_ts(node, with_idx)
    assert ok.returncode == 0, ok.stderr[-3000:]
    got = json.loads(ok.stdout)
    _, messages = _python_messages(with_idx)
    assert got["full"]["count"] == len(messages) == 12 * (40 * 2 + 1)
    assert got["full"]["channels"] == got["reverse"]["channels"] == _expected(messages)
    bad = _read_ts(node, without)
    assert bad.returncode == 1
    assert "chunk index without message indexes" in bad.stderr
