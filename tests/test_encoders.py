"""The fast paths of the logger produce what the libraries would: same MCAP bytes, decodable protobuf."""
import io

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from mcap.writer import CompressionType, Writer

from twin.log.fastwriter import FastWriter
from twin.log.proto import (FrameTransformEncoder, RecordEncoder, StepEncoder, file_descriptor, message_class)


def _write(cls, batched=False, compression=CompressionType.ZSTD):
    b = io.BytesIO()
    w = cls(b, compression=compression, chunk_size=4096, enable_crcs=True, enable_data_crcs=True)
    w.start()
    sid = w.register_schema("x", "protobuf", b"")
    chans = [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(3)]
    rng = np.random.default_rng(0)
    for step in range(500):
        datas = [rng.bytes(int(rng.integers(0, 300))) for _ in chans]
        if batched:
            w.add_step(chans, step * 1000, datas, step)
        else:
            for c, d in zip(chans, datas):
                w.add_message(c, step * 1000, d, step * 1000, step)
    w.finish()
    return b.getvalue()


def _messages(data):
    from mcap.reader import make_reader

    r = make_reader(io.BytesIO(data), validate_crcs=True)
    return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in r.iter_messages(log_time_order=False)]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_fast_writer_bytes_identical_to_mcap(compression):
    """Same bytes as mcap's writer (its buffers reused from chunk to chunk, an uncompressed chunk included)."""
    ref = _write(Writer, compression=compression)
    assert _write(FastWriter, compression=compression) == ref
    # a step batch closes chunks only between steps; the messages and their order are the same
    batched = _write(FastWriter, batched=True, compression=compression)
    assert _messages(batched) == _messages(ref)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=40))
def test_record_encoder_decodes_with_protobuf(values):
    names = [f"f{i}" for i in range(len(values))]
    cls = message_class(file_descriptor("M", names), "M")
    msg = cls.FromString(RecordEncoder(len(values)).encode(np.array(values)))
    assert [getattr(msg, n) for n in names] == values


def test_step_encoder_groups():
    sizes = [3, 14, 1]
    vals = np.arange(18, dtype=float) * 0.5 - 2
    out = StepEncoder(sizes).encode(vals)
    o = 0
    for size, data in zip(sizes, out):
        names = [f"v{i}" for i in range(size)]
        msg = message_class(file_descriptor("G", names), "G").FromString(data)
        assert [getattr(msg, n) for n in names] == vals[o:o + size].tolist()
        o += size
    big = StepEncoder([20]).encode(np.arange(20.0))[0]  # two-byte keys: the per-group path
    assert big == RecordEncoder(20).encode(np.arange(20.0))


@pytest.mark.parametrize("t_ns", [0, 1, 999_999_999, 1_000_000_000, 12_345_678_901])
def test_frame_transform_encoder_matches_foxglove(t_ns):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    data = FrameTransformEncoder("world", "table").encode(t_ns, (0.1, -0.2, 0.0), (0.01, 0.02, -0.0003, 0.9997))
    m = FrameTransform.FromString(data)
    assert m.timestamp.ToNanoseconds() == t_ns and m.parent_frame_id == "world" and m.child_frame_id == "table"
    assert (m.translation.x, m.translation.y, m.translation.z) == (0.1, -0.2, 0.0)
    assert (m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w) == (0.01, 0.02, -0.0003, 0.9997)


def test_fast_reader_yields_what_mcap_reads(tmp_path):
    from mcap.reader import make_reader

    from twin.log.fastreader import iter_chunk_messages, readable

    p = tmp_path / "x.mcap"
    p.write_bytes(_write(FastWriter, batched=True))
    with open(p, "rb") as fh:
        ref = [(c.id, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert list(iter_chunk_messages(p)) == ref
    assert readable(p) is None
    p.write_bytes(p.read_bytes()[:-100])
    assert readable(p) is not None


@pytest.mark.parametrize("message_indexes", [True, False])
def test_step_block_same_bytes_as_add_step(message_indexes):
    """A StepBlock (records laid out once, values scattered in) writes what add_step writes from the encoder,
    with message indexes (mcap's per-message bookkeeping) and without (the logger's batched path)."""
    from mcap.writer import IndexType

    from twin.log.fastwriter import StepBlock

    index_types = IndexType.ALL if message_indexes else IndexType.ALL & ~IndexType.MESSAGE

    sizes = [3, 22, 15, 1]                       # one- and two-byte protobuf keys
    enc = StepEncoder(sizes)
    rng = np.random.default_rng(1)

    def write(mode):
        b = io.BytesIO()
        w = FastWriter(b, compression=CompressionType.ZSTD, chunk_size=2048, enable_crcs=True, enable_data_crcs=True,
                       index_types=index_types)
        w.start()
        sid = w.register_schema("x", "protobuf", b"")
        chans = [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(len(sizes) + 1)]
        block = StepBlock(chans[:-1], enc.layouts)
        batch = []
        cut = np.random.default_rng(2)   # batch sizes (not from ``rng``: every mode draws the same values)

        def flush():  # add_rows: a batch of steps at once (the writer calls this before any other record)
            if batch:
                rows = np.array([v for v, _, _ in batch])
                times = [t for _, t, _ in batch]
                seqs = [t // 7919 for t in times]
                i = 0
                while i < len(batch):   # the extra message as a tail: runs of steps whose extras have one length
                    j = i
                    while j < len(batch) and len(batch[j][2]) == len(batch[i][2]):
                        j += 1
                    data = np.frombuffer(b"".join(e for _, _, e in batch[i:j]), dtype=np.uint8).reshape(j - i, -1)
                    filled = block.fill_rows(rows[i:j], times[i:j], seqs[i:j], [(chans[-1], data)])
                    w.add_rows(block, filled, times[i:j], seqs[i:j], [chans[-1]])
                    i = j
                batch.clear()

        w.before_write = flush
        for step in range(300):
            vals = rng.standard_normal(sum(sizes)) * 10.0 ** rng.integers(-300, 300)
            extra = rng.bytes(int(rng.choice([7, 7, 7, 7, 7, 7, 7, 0, 33])))   # runs of one length, and changes
            if mode == "block":
                w.add_block(block, vals, step * 7919, step, [chans[-1]], [extra])
            elif mode == "rows":
                batch.append((vals, step * 7919, extra))
                if len(batch) == int(cut.integers(1, 40)):
                    flush()
            else:
                w.add_step(chans, step * 7919, enc.encode(vals) + [extra], step)
            if step % 97 == 0:   # another record between steps: the batch goes in first
                w.add_message(chans[0], step * 7919, b"event", step * 7919, step)
        w.finish()
        return b.getvalue()

    state = rng.bit_generator.state
    ref = write("step")
    for mode in ("block", "rows"):
        rng.bit_generator.state = state
        assert write(mode) == ref, mode
    a = ref
    assert len(_messages(a)) == 300 * (len(sizes) + 1) + 4


def test_frame_transform_rows_same_as_one_by_one():
    enc = FrameTransformEncoder("world", "table")
    rng = np.random.default_rng(3)
    times = [0, 1, 999_999_999, 1_000_000_000, 12_345_678_901, 5_000_000]
    tr, rot = rng.standard_normal((6, 3)), rng.standard_normal((6, 4))
    assert enc.encode_rows(times, tr, rot) == [enc.encode(t, a, b) for t, a, b in zip(times, tr.tolist(), rot.tolist())]


def test_frame_transform_runs_over_a_long_run_match_one_by_one():
    """Consecutive 1 ms steps over 130 s (seconds fields of 1 and 2 bytes, nanos varints of 0, 3, 4 and 5 bytes) and
    odd times (every varint length): runs of one layout, bytes equal to ``encode`` step by step."""
    enc = FrameTransformEncoder("world", "table")
    times = list(range(0, 130_000_000_000, 1_000_000)) + [1, 127, 128, 16_383, 16_384, 2**21, 2**28 - 1, 2**28,
                                                           999_999_999, 2**40 + 5, 0]
    rng = np.random.default_rng(5)
    tr, rot = rng.standard_normal((len(times), 3)), rng.standard_normal((len(times), 4))
    runs = enc.encode_runs(times, tr, rot)
    assert [a for a, _, _ in runs][0] == 0 and runs[-1][1] == len(times)
    assert all(b == a2 for (_, b, _), (a2, _, _) in zip(runs, runs[1:]))
    assert len(runs) <= 4 * 131 + 11   # consecutive steps share layouts: ≤ 4 a second (nanos 0, 3, 4, 5 bytes)
    rows = [row.tobytes() for _, _, data in runs for row in data]
    assert rows == [enc.encode(t, a, b) for t, a, b in zip(times, tr.tolist(), rot.tolist())]
    with pytest.raises(ValueError):
        enc.encode_runs([-1], tr[:1], rot[:1])


def test_writer_survives_a_profiler_that_keeps_frames(tmp_path):
    """The writer reuses its buffers, which refuse a write while any view of them is alive. A sampling profiler
    (Dask's, in every sweep worker) keeps frames, and so their locals, alive after they return: the views must be
    released explicitly. Before they were, the second attachment of a log raised BufferError under such a
    profiler (a sweep's campaign failed with 'internal error: BufferError')."""
    import os
    import sys

    from twin.log.fastwriter import StepBlock
    from twin.log.mcap_log import Unbuffered

    held = []

    def keep_frames(frame, event, arg):
        if event == "return":
            held.append(frame)

    path = tmp_path / "held.mcap"
    raw = open(path, "wb", buffering=0)
    enc = StepEncoder([5, 20])
    sys.setprofile(keep_frames)
    try:
        w = FastWriter(Unbuffered(raw), compression=CompressionType.ZSTD, chunk_size=4096)
        w.start()
        sid = w.register_schema("x", "protobuf", b"")
        chans = [w.register_channel(f"/c{i}", "protobuf", sid) for i in range(2)]
        block = StepBlock(chans, enc.layouts)
        for i in range(3):
            w.add_attachment(create_time=0, log_time=0, name=f"a{i}", media_type="x", data=os.urandom(50_000))
        for start in range(0, 600, 50):   # chunks of ~4 KiB: a dozen finalised under the profiler
            times = list(range(start * 1000, (start + 50) * 1000, 1000))
            rows = np.arange(50 * 25, dtype=float).reshape(50, 25) + start
            w.add_rows(block, block.fill_rows(rows, times, list(range(start, start + 50))), times,
                       list(range(start, start + 50)))
        w.add_metadata("end", {"ok": "1"})
        w.finish()
    finally:
        sys.setprofile(None)
        raw.close()
    assert len(held) > 100
    assert len(_messages(path.read_bytes())) == 600 * 2
