"""Message indexes: the logger writes them after every chunk exactly as mcap's writer lays them out, the batched
path (``add_rows``) gives mcap's bytes, and every reader here (verify, recover, the fast reader, replay's
``read_log``) works on logs with and without them (logs written before they came back have none)."""
import io
import struct
from collections import Counter

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import MessageIndex
from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, IndexType, Writer

import twin.log.mcap_log as mcap_log
from twin.log.fastreader import iter_chunk_messages, read_summary
from twin.log.fastwriter import FastWriter, StepBlock
from twin.log.recover import recover
from twin.log.reader import read_log
from twin.log.verify import verify

from conftest import short_run_log

WITHOUT = IndexType.ALL & ~IndexType.MESSAGE


@pytest.fixture(scope="module", params=["with", "without"])
def log(request, tmp_path_factory):
    """The same short run logged with message indexes (the default) and without (as logs were before)."""
    return request.param, short_run_log(tmp_path_factory.mktemp(request.param), "idx", 5,
                                        WITHOUT if request.param == "without" else None)


def _chunk_records(blob: bytes, ci) -> bytes:
    """The uncompressed records of the chunk record ``blob``."""
    pos = 9 + 28
    (n,) = struct.unpack_from("<I", blob, pos)
    compression = blob[pos + 4:pos + 4 + n].decode()
    pos += 4 + n
    (n,) = struct.unpack_from("<Q", blob, pos)
    data = blob[pos + 8:pos + 8 + n]
    assert compression == "zstd"
    return zstandard.ZstdDecompressor().decompress(data, max_output_size=ci.uncompressed_size)


def test_default_logger_writes_message_indexes_as_mcap_does():
    assert mcap_log.INDEX_TYPES & IndexType.MESSAGE


def test_message_indexes_are_mcaps_layout(log):
    """After each chunk: one MessageIndex record per channel of the chunk, in the order of the channels' first
    message in it, entries (log time, offset in the chunk's records) in file order, byte for byte what mcap's
    ``MessageIndex.write`` makes of them; the chunk index points at each record and spans them all."""
    mode, path = log
    data = path.read_bytes()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    total = 0
    for ci in chunks:
        records = _chunk_records(data[ci.chunk_start_offset:ci.chunk_start_offset + ci.chunk_length], ci)
        entries = {}   # channel -> [(log time, offset)], in first-appearance order
        p = 0
        while p < len(records):
            op, ln = struct.unpack_from("<BQ", records, p)
            if op == 0x05:
                ch, _seq, t, _pub = struct.unpack_from("<HIQQ", records, p + 9)
                entries.setdefault(ch, []).append((t, p))
            p += 9 + ln
        start = ci.chunk_start_offset + ci.chunk_length
        region = data[start:start + ci.message_index_length]
        if mode == "without":
            assert ci.message_index_length == 0 and ci.message_index_offsets == {}
            assert data[start] != 0x07   # the next record is no message index
            continue
        rb = RecordBuilder()
        offsets = {}
        for ch, recs in entries.items():
            offsets[ch] = start + rb.count
            MessageIndex(channel_id=ch, records=recs).write(rb)
        assert region == bytes(rb.end())
        assert list(ci.message_index_offsets.items()) == list(offsets.items())
        total += sum(len(r) for r in entries.values())
    if mode == "with":
        assert total == summary.statistics.message_count


def test_readers_work_with_and_without_message_indexes(log, tmp_path):
    """verify passes, the fast reader and mcap's reader read the same messages, replay's reader reads every
    step, and a damaged middle chunk is recovered with the same losses either way."""
    mode, path = log
    checks = verify(path)
    assert all(c.ok for c in checks), checks
    summary = read_summary(path)
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    fast = Counter((topics[c], t, bytes(d)) for c, t, d in iter_chunk_messages(path, summary))
    with open(path, "rb") as fh:
        ref = Counter((c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages())
    assert fast == ref and sum(fast.values()) == summary.statistics.message_count
    steps = int(read_log(path).metadata["run_end"]["steps"])
    assert len(read_log(path).fmu("table").times_ns) == steps

    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    mid = chunks[len(chunks) // 2]
    damaged = bytearray(path.read_bytes())
    damaged[mid.chunk_start_offset + mid.chunk_length // 2] ^= 0x20
    src = tmp_path / "damaged.mcap"
    src.write_bytes(bytes(damaged))
    r = recover(src, tmp_path / "recovered.mcap")
    assert r["chunks_lost"] == 1
    lost = Counter({k: n for k, n in ref.items() if mid.message_start_time <= k[1] <= mid.message_end_time})
    per_topic = Counter()
    for (topic, _, _), n in lost.items():
        per_topic[topic] += n
    assert {k.rsplit("[", 1)[0]: e["messages"] for k, e in r["lost"].items()} == dict(per_topic)
    out = tmp_path / "recovered.mcap"
    assert Counter((topics[c], t, bytes(d)) for c, t, d in iter_chunk_messages(out)) == ref - lost
    assert read_summary(out).chunk_indexes[0].message_index_offsets   # the recovered file has them


def _steps(n_steps: int, channels: int, rng):
    times = [i * 1_000_000 for i in range(n_steps)]
    rows = rng.standard_normal((n_steps, 2 * channels))
    return times, rows


@pytest.mark.parametrize("chunk_size,channels", [(3000, 1), (1 << 24, 3)])
def test_add_rows_gives_mcaps_bytes(chunk_size, channels):
    """The logger's batched path (``add_rows``, index entries kept as runs) against mcap's own writer adding the
    same messages one by one, message indexes on: the same bytes. With one channel a step is one message, so the
    chunks end where mcap ends them; with several, one chunk (closed by ``finish``) holds them all."""
    rng = np.random.default_rng(7)
    times, rows = _steps(1500, channels, rng)
    layout = (bytes(18), [1, 10])   # two doubles, field keys and all

    def setup(cls):
        b = io.BytesIO()
        w = cls(b, chunk_size=chunk_size, compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                enable_crcs=True, enable_data_crcs=True)
        w.start()
        sid = w.register_schema("x", "protobuf", b"")
        return b, w, [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(channels)]

    b, w, chans = setup(FastWriter)
    block = StepBlock(chans, [layout] * channels)
    cut = np.random.default_rng(8)
    i = 0
    while i < len(times):
        j = min(len(times), i + int(cut.integers(1, 200)))
        seqs = list(range(i, j))
        w.add_rows(block, block.fill_rows(rows[i:j], times[i:j], seqs), times[i:j], seqs)
        if cut.random() < 0.2:   # a single message between batches
            w.add_message(chans[0], times[j - 1], b"x" * 5, times[j - 1], j - 1)
        i = j
    w.finish()
    ours = b.getvalue()

    # the same messages, one add_message each, through mcap's Writer
    msgs = []
    for _, c, m in make_reader(io.BytesIO(ours)).iter_messages(log_time_order=False):
        msgs.append((c.id, m.log_time, m.data, m.publish_time, m.sequence))
    b2, w2, chans2 = setup(Writer)
    assert chans2 == chans
    for ch, t, d, pub, seq in msgs:
        w2.add_message(ch, t, d, pub, seq)
    w2.finish()
    assert len(msgs) > 1500 * channels
    summary = make_reader(io.BytesIO(ours)).get_summary()
    assert len(summary.chunk_indexes) > (3 if chunk_size < 1 << 20 else 0)
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
    assert ours == b2.getvalue()


def test_bench_measures_both_layouts():
    """``bench_message_indexes`` (twin bench) logs the same moving run both ways: each message costs 16 bytes of
    index entry more with them (plus a record header per channel and chunk), and the default is reported."""
    from bench.benchmarks import bench_message_indexes

    r = bench_message_indexes(600, rounds=2)
    extra = r["mcap_bytes_per_message_with_message_indexes"] - r["mcap_bytes_per_message_without_message_indexes"]
    assert 16.0 <= extra < 17.0
    extra = (r["mcap_bytes_per_message_with_message_indexes_holding"]
             - r["mcap_bytes_per_message_without_message_indexes_holding"])
    assert 16.0 <= extra < 17.0
    assert r["log_message_indexes"] is True
    assert r["message_index_cost_ratio"] == pytest.approx(
        r["logged_step_us_with_message_indexes"] / r["logged_step_us_without_message_indexes"])
