"""The chunk walk in runs (``twin.log.chunkwalk``): whatever hint it gets — the message indexes of the log, none,
part of them, garbage, offsets of fake records hidden inside message data — it reads exactly the messages, in
exactly the order, and stops with exactly the error of the record-by-record walk (``fastreader.chunk_messages``);
``verify``'s scan reads the same arrays from a log whose message indexes were scrambled."""
import struct

import numpy as np
import pytest

from twin.log.chunkwalk import index_offsets, walk_chunk
from twin.log.fastreader import chunk_messages, read_summary
from twin.log.verify import scan, verify

MSG = struct.Struct("<BQHIQQ")


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _message(ch: int, seq: int, t: int, data: bytes) -> bytes:
    return MSG.pack(0x05, 22 + len(data), ch, seq, t, t) + data


def _chunk(rng, n_steps=60):
    """A chunk's records as mcap lays them out (a Schema and Channels first, a Channel later, an unknown opcode),
    messages of varying lengths, one message whose data hides a chain of fake Message records; the true
    message offsets and the first fake one's."""
    out, offsets, fake_at = bytearray(), [], None
    out += _record(0x03, struct.pack("<H", 1) + struct.pack("<I", 1) + b"s" + struct.pack("<I", 0) + struct.pack("<I", 0))
    for ch in (1, 2):
        out += _record(0x04, struct.pack("<HH", ch, 1) + struct.pack("<I", 1) + b"t" + struct.pack("<I", 0)
                       + struct.pack("<I", 0))
    for k in range(n_steps):
        for ch in (1, 2):
            offsets.append(len(out))
            out += _message(ch, k, k * 1000, rng.bytes(int(rng.integers(0, 40))))
        if k == 20:
            out += _record(0x04, struct.pack("<HH", 3, 1) + struct.pack("<I", 1) + b"u" + struct.pack("<I", 0)
                           + struct.pack("<I", 0))
            out += _record(0x0A, b"unknown opcode, stepped over")
        if k == 30:   # fake records inside the data of a real one: a self-consistent chain of its own
            fake = _message(9, 999, 1, b"") + _message(9, 998, 2, b"xy")
            offsets.append(len(out))
            fake_at = len(out) + 31
            out += _message(3, k, k * 1000, fake)
    return bytes(out), np.array(offsets, dtype=np.int64), fake_at


def _reference(records: bytes):
    return [(ch, seq, t, len(d)) for ch, seq, t, d in chunk_messages(records)]


def _walked(m):
    return list(zip(m.channel.tolist(), m.sequence.tolist(), m.log_time.tolist(), (m.length - 22).tolist()))


def _hints(rng, records, offsets, fake):
    yield "none", None
    yield "exact", offsets
    yield "empty", np.zeros(0, dtype=np.uint64)
    yield "every third", offsets[::3]
    yield "reversed and duplicated", np.r_[offsets[::-1], offsets, offsets[5:9]]
    yield "shifted by one byte", offsets + 1
    yield "random bytes", rng.integers(0, len(records), 500)
    yield "out of range", np.array([2 ** 64 - 1, len(records), len(records) - 1, 2 ** 63], dtype=np.uint64)
    yield "negative", np.array([-1, -31, 0], dtype=np.int64)
    # the fake chain inside message 30's data, with and without the true offsets
    inner = np.flatnonzero(np.frombuffer(records, np.uint8) == 0x05)
    yield "every 0x05 byte", inner
    yield "every 0x05 byte and the truth", np.r_[inner, offsets]
    yield "one fake", np.r_[offsets, fake]
    yield "the fake chain", np.r_[offsets[:40], fake, fake + 31, offsets[40:]]


def test_any_hint_gives_the_record_by_record_walk():
    rng = np.random.default_rng(7)
    records, offsets, fake = _chunk(rng)
    want = _reference(records)
    seen_others = []
    for name, hint in _hints(rng, records, offsets, fake):
        others = []
        m = walk_chunk(records, hint, lambda op, body: others.append((op, bytes(body))))
        assert _walked(m) == want, name
        assert m.position.tolist() == offsets.tolist(), name
        assert [op for op, _ in m.others] == [0x03, 0x04, 0x04, 0x04], name
        seen_others.append(others)
        if name == "exact":     # the truth is taken in runs: only what is not a message is read one by one
            assert m.singles == 0 and m.runs == 2, (m.runs, m.singles)
        if name == "none":
            assert m.runs == 0 and m.singles == len(offsets)
    assert all(o == seen_others[0] for o in seen_others)


@pytest.mark.parametrize("damage", ["length past the end", "opcode 0", "short message", "cut off", "bad schema"])
def test_a_damaged_chain_gives_the_same_error_with_any_hint(damage):
    rng = np.random.default_rng(11)
    records, offsets, fake = _chunk(rng)
    d = bytearray(records)
    k = offsets[len(offsets) // 2]
    if damage == "length past the end":
        struct.pack_into("<Q", d, k + 1, len(d))
    elif damage == "opcode 0":
        d[k] = 0
    elif damage == "short message":
        struct.pack_into("<Q", d, k + 1, 21)
    elif damage == "cut off":
        d = d[:k + 5]
    else:
        struct.pack_into("<I", d, 9 + 2, 1 << 30)    # the schema's name length runs past its record
    d = bytes(d)

    def parse(op, body):
        from mcap.data_stream import ReadDataStream
        import io
        from mcap.records import Channel, Schema
        try:
            (Schema if op == 0x03 else Channel).read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:
            raise ValueError(f"record does not parse ({type(exc).__name__})") from None

    if damage == "bad schema":
        want = "record does not parse"
    else:
        with pytest.raises(ValueError) as ref:
            _reference(d)
        want = str(ref.value)
    for name, hint in _hints(rng, d, offsets, fake):
        with pytest.raises(ValueError) as got:
            walk_chunk(d, hint, parse)
        assert want in str(got.value), (name, str(got.value), want)


def test_index_offsets_reads_message_index_bodies_and_ignores_what_does_not_hold():
    good = struct.pack("<HI", 1, 32) + struct.pack("<QQQQ", 5, 100, 6, 200)
    short = struct.pack("<HI", 2, 48) + struct.pack("<QQ", 7, 300)       # says 48 bytes, holds 16
    odd = struct.pack("<HI", 3, 12) + bytes(12)
    assert index_offsets([good, short, odd, b"\x01"]).tolist() == [100, 200]
    assert index_offsets([]).tolist() == []


def _scramble_message_indexes(data: bytes, summary, how: str) -> bytes:
    """The log with every MessageIndex entry's offset changed (the data-section CRC is then wrong, nothing else)."""
    d = bytearray(data)
    rng = np.random.default_rng(3)
    for ci in summary.chunk_indexes:
        for _cid, at in ci.message_index_offsets.items():
            (n,) = struct.unpack_from("<I", d, at + 9 + 2)
            entries = np.frombuffer(bytes(d[at + 15:at + 15 + n]), dtype="<u8").reshape(-1, 2).copy()
            if how == "reversed":
                entries[:, 1] = entries[::-1, 1]
            elif how == "shifted":
                entries[:, 1] += 9
            else:
                entries[:, 1] = rng.integers(0, ci.uncompressed_size, len(entries))
            d[at + 15:at + 15 + n] = entries.tobytes()
    return bytes(d)


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A real log of a short trajectory (a few chunks)."""
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import parse_scenario

    scen = parse_scenario('name = "walk"\nkind = "trajectory"\n[run]\nseed = 1\nhold_s = 1.6\n[controller]\n'
                          'mode = "linear"\n[load]\npayload_kg = 0.0\n[experiment]\n'
                          'points = [[0.0, 1.0, -1.0], [0.4, -1.5, 1.5]]\n', "walk.toml")
    res = execute(scen, tmp_path_factory.mktemp("walk"), progress=False)
    return res.run_dir / f"{res.run_id}.mcap"


@pytest.mark.parametrize("how", ["reversed", "shifted", "random"])
def test_scan_reads_the_same_messages_from_a_log_whose_message_indexes_lie(short_log, tmp_path, how):
    path = short_log
    assert all(c.ok for c in verify(path))
    summary = read_summary(path)
    assert len(summary.chunk_indexes) >= 2
    bad = tmp_path / "lying.mcap"
    bad.write_bytes(_scramble_message_indexes(path.read_bytes(), summary, how))
    a, b = scan(path), scan(bad)
    assert a.messages.keys() == b.messages.keys() and a.chunks_ok == b.chunks_ok == len(summary.chunk_indexes)
    for cid in a.messages:
        assert np.array_equal(a.messages[cid], b.messages[cid]) and np.array_equal(a.log_times[cid],
                                                                                    b.log_times[cid]), cid
    assert sum(len(v) for v in b.messages.values()) == summary.statistics.message_count
    checks = {c.name: c for c in verify(bad)}
    assert not checks["records"].ok and "data section" in checks["records"].detail   # the change is seen
    assert all(checks[k].ok for k in ("counts", "sequence", "steps")), checks


def _mcap_decoded(path):
    """Every message decoded by mcap's reader and the protobuf classes of the file's schemas, per topic."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = {}
    with open(path, "rb") as fh:
        for _, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def _same_as_mcap(log, path):
    ref = _mcap_decoded(path)
    assert {c.topic for c in log.channels.values()} == set(ref)
    for ch in log.channels.values():
        want = ref[ch.topic]
        assert np.asarray(ch.times_ns).tolist() == [t for t, _ in want], ch.topic
        if ch.columns:
            for name, col in ch.columns.items():
                assert col.tobytes() == np.array([getattr(m, name) for _, m in want]).tobytes(), (ch.topic, name)
        else:
            assert [m.SerializeToString() for m in ch.messages] == [m.SerializeToString() for _, m in want]


def test_read_log_gives_what_mcaps_reader_decodes_in_one_or_two_passes(short_log):
    from twin.log.reader import chunk_data_for, read_log

    log = read_log(short_log)
    _same_as_mcap(log, short_log)
    assert log.fmu("table").columns and len(log.topic("/tf")[0].messages) == len(log.fmu("table").times_ns)
    chunks = chunk_data_for(short_log)        # the audit's one pass: verify collects, read_log decodes
    assert all(c.ok for c in verify(short_log, on_chunk=chunks.add))
    assert set(chunks.doubles) == {cid for cid, c in log.channels.items() if c.topic.startswith("/fmu/")}
    _same_as_mcap(read_log(short_log, chunks), short_log)


def test_read_log_decodes_messages_of_another_layout_by_protobuf(short_log, tmp_path):
    """Messages that protobuf writes (a 0.0 field left out, so not the logger's fixed layout) in some chunks:
    those chunks are decoded by protobuf, the others as doubles, and the columns are what protobuf gives."""
    from forge import message_class, rewrite
    from twin.log.reader import chunk_data_for, read_log

    cls = message_class(short_log, "/fmu/table")

    def reencode(topic, seq, t, data):
        if topic == "/fmu/table" and seq < 3:
            msg = cls.FromString(data)
            msg.payload_kg = 0.0                 # proto3 leaves a 0.0 out: a shorter message
            data = msg.SerializeToString()
        return seq, t, data

    forged = rewrite(short_log, tmp_path / "mixed.mcap", message=reencode)
    chunks = chunk_data_for(forged)
    verify(forged, on_chunk=chunks.add)
    table = next(cid for cid, c in read_summary(forged).channels.items() if c.topic == "/fmu/table")
    assert {p[0] for p in chunks.parts(table)} == {"values", "bytes"}
    _same_as_mcap(read_log(forged), forged)
    _same_as_mcap(read_log(forged, chunks), forged)
