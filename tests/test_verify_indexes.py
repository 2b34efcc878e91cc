"""``twin verify``'s ``indexes`` check: a log whose chunks verify but whose MessageIndex, ChunkIndex or
Statistics records say something else fails, naming where; a clean log passes; a log written without message
indexes passes with that part not applicable; and an indexed reader shows a forgery's readers other data.

Each forgery rewrites a real short run's file record by record (``_reassemble``: every offset the file's own
records hold moved, the data-section and summary CRCs and the manifest recomputed; with no change it gives the
file's bytes back), so every other check of verify still passes on it: only ``indexes`` can catch it."""
import hashlib
import io
import json
import shutil
import struct
import zlib
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import AttachmentIndex, Channel, ChunkIndex, MetadataIndex, Statistics, SummaryOffset
from mcap.writer import IndexType

from twin.log.mcap_log import manifest_path
from twin.log.verify import verify

from conftest import run_twin, short_run_log

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")


def _run(folder: Path, index_types=None) -> Path:
    return short_run_log(folder, "idxcheck", 5, index_types)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A short real run (~4 s simulated, 5 chunks), logged with message indexes (the default)."""
    return _run(tmp_path_factory.mktemp("idx_with"))


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    """The same run logged without message indexes (chunk indexes and statistics still written)."""
    return _run(tmp_path_factory.mktemp("idx_without"), IndexType.ALL & ~IndexType.MESSAGE)


def _records(blob: bytes):
    p = 8
    while p < len(blob) - 8:
        op, ln = _HEAD.unpack_from(blob, p)
        yield p, op, blob[p + 9:p + 9 + ln]
        p += 9 + ln
        if op == Opcode.FOOTER:
            return


def _encode(rec) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    return b.end()


def _read(cls, body: bytes):
    return cls.read(ReadDataStream(io.BytesIO(body)))


def _reassemble(src: Path, dst: Path, data_edit=None, summary_edit=None) -> Path:
    """``src`` rewritten as ``dst``: ``data_edit(offset, op, body)`` returns each data-section record's new body
    (None: dropped), ``summary_edit(record)`` may change each parsed ChunkIndex / Statistics record in place.
    Every offset and length the file's records hold is moved to where its record now is, the data-section and
    summary CRCs are recomputed and the manifest is rewritten (SHA-256, bytes): the forger's complete job."""
    blob = Path(src).read_bytes()
    recs = list(_records(blob))
    out = bytearray(MAGIC)
    moved = {}
    k = 0
    for k, (off, op, body) in enumerate(recs):
        moved[off] = len(out)
        if op == Opcode.DATA_END:
            break
        if data_edit is not None:
            body = data_edit(off, op, body)
        if body is not None:
            out += _HEAD.pack(op, len(body)) + body
    out += _HEAD.pack(Opcode.DATA_END, 4) + struct.pack("<I", zlib.crc32(bytes(out)))
    footer = None
    for off, op, body in recs[k + 1:]:
        moved[off] = len(out)
        if op == Opcode.FOOTER:
            footer = body
            break
        if op == Opcode.CHUNK_INDEX:
            ci = _read(ChunkIndex, body)
            first = ci.chunk_start_offset + ci.chunk_length
            if ci.message_index_length:
                ci.message_index_length = moved[first + ci.message_index_length] - moved[first]
            ci.chunk_start_offset = moved[ci.chunk_start_offset]
            ci.message_index_offsets = {c: moved[o] for c, o in ci.message_index_offsets.items()}
            if summary_edit is not None:
                summary_edit(ci)
            body = _encode(ci)[9:]
        elif op == Opcode.STATISTICS:
            st = _read(Statistics, body)
            if summary_edit is not None:
                summary_edit(st)
            body = _encode(st)[9:]
        elif op == Opcode.CHANNEL and summary_edit is not None:
            ch = _read(Channel, body)
            summary_edit(ch)
            body = _encode(ch)[9:]
        elif op == Opcode.SUMMARY_OFFSET:
            so = _read(SummaryOffset, body)
            so.group_start = moved[so.group_start]
            body = _encode(so)[9:]
        elif op in (Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX):
            rec = _read(AttachmentIndex if op == Opcode.ATTACHMENT_INDEX else MetadataIndex, body)
            rec.offset = moved[rec.offset]
            body = _encode(rec)[9:]
        out += _HEAD.pack(op, len(body)) + body
    summary_start, summary_offset_start, _crc = struct.unpack("<QQI", footer)
    summary_start = moved[summary_start] if summary_start else 0
    summary_offset_start = moved[summary_offset_start] if summary_offset_start else 0
    tail = _HEAD.pack(Opcode.FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)
    crc = zlib.crc32(bytes(out[summary_start:]) + tail) if summary_start else 0
    out += tail + struct.pack("<I", crc) + MAGIC
    dst = Path(dst)
    dst.write_bytes(bytes(out))
    manifest = json.loads(manifest_path(src).read_text())
    manifest.update(sha256=hashlib.sha256(bytes(out)).hexdigest(), bytes=len(out))
    manifest_path(dst).write_text(json.dumps(manifest))
    return dst


def _index_bodies(path: Path):
    """[(offset, channel id, [(log time, offset) …])] of every MessageIndex record, file order."""
    out = []
    for off, op, body in _records(path.read_bytes()):
        if op == Opcode.MESSAGE_INDEX:
            cid, n = struct.unpack_from("<HI", body, 0)
            pairs = struct.unpack_from(f"<{n // 8}Q", body, 6)
            out.append((off, cid, list(zip(pairs[0::2], pairs[1::2]))))
    return out


def _mi_body(cid: int, pairs) -> bytes:
    return struct.pack("<HI", cid, 16 * len(pairs)) + b"".join(struct.pack("<QQ", t, o) for t, o in pairs)


def _only_indexes_fail(path: Path):
    """The ``indexes`` check, after asserting that every other check of verify passes on ``path``."""
    checks = {c.name: c for c in verify(path)}
    assert [n for n, c in checks.items() if not c.ok] == ["indexes"], checks
    return checks["indexes"]


def test_clean_log_passes(clean):
    checks = verify(clean)
    assert all(c.ok for c in checks), checks
    ix = next(c for c in checks if c.name == "indexes")
    assert "MessageIndex records list exactly their messages" in ix.detail and "ChunkIndex" in ix.detail
    assert "Statistics" in ix.detail and "not applicable" not in ix.detail


def test_reassembly_without_change_gives_the_same_bytes(clean, tmp_path):
    out = _reassemble(clean, tmp_path / clean.name)
    assert out.read_bytes() == clean.read_bytes()


def test_log_without_message_indexes_passes_not_applicable(bare):
    checks = verify(bare)
    assert all(c.ok for c in checks), checks
    ix = next(c for c in checks if c.name == "indexes")
    assert ix.detail.startswith("not applicable") and "ChunkIndex records match" in ix.detail
    assert not any(op == Opcode.MESSAGE_INDEX for _, op, _ in _records(bare.read_bytes()))


def test_message_index_offset_rewritten_to_another_message(clean, tmp_path):
    """(a) One entry of the first MessageIndex points at a message of another channel."""
    first, second = _index_bodies(clean)[:2]
    victim = first[0]

    def edit(off, op, body):
        if off == victim:
            pairs = list(first[2])
            pairs[3] = (pairs[3][0], second[2][3][1])
            return _mi_body(first[1], pairs)
        return body

    forged = _reassemble(clean, tmp_path / clean.name, edit)
    ix = _only_indexes_fail(forged)
    assert f"[{first[1]}]: MessageIndex entry at offset {second[2][3][1]} points at a message of channel " \
           f"{second[1]}" in ix.detail, ix.detail
    assert ix.detail.startswith("chunk at byte ")


def test_message_index_entry_dropped(clean, tmp_path):
    """(b) One entry left out of a MessageIndex of the second chunk (the record and everything after it move)."""
    chunks = [ci for ci in make_reader(open(clean, "rb")).get_summary().chunk_indexes]
    second = sorted(chunks, key=lambda c: c.chunk_start_offset)[1]
    victim = second.message_index_offsets[max(second.message_index_offsets)]
    rec = next(r for r in _index_bodies(clean) if r[0] == victim)
    dropped = rec[2][10]

    def edit(off, op, body):
        return _mi_body(rec[1], rec[2][:10] + rec[2][11:]) if off == victim else body

    forged = _reassemble(clean, tmp_path / clean.name, edit)
    assert forged.stat().st_size == clean.stat().st_size - 16
    ix = _only_indexes_fail(forged)
    assert (f"chunk at byte {second.chunk_start_offset}, " in ix.detail and
            f"[{rec[1]}]: MessageIndex leaves out the message at offset {dropped[1]} (log time {dropped[0]} ns"
            in ix.detail), ix.detail


def test_chunk_index_end_time_changed_and_the_indexed_reader_misses_messages(clean, tmp_path):
    """(c) The first ChunkIndex ends 50 ms early. mcap's indexed reader (a seekable file: it goes through the
    chunk indexes) then gives a window of the log without the messages of those 50 ms that the chunk holds."""
    first = min(make_reader(open(clean, "rb")).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    true_end = first.message_end_time

    def edit(rec):
        if isinstance(rec, ChunkIndex) and rec.message_end_time == true_end:
            rec.message_end_time = true_end - 50_000_000

    forged = _reassemble(clean, tmp_path / clean.name, summary_edit=edit)
    ix = _only_indexes_fail(forged)
    assert (f"chunk at byte {first.chunk_start_offset}: ChunkIndex message_end_time {true_end - 50_000_000}, "
            f"the chunk's {true_end}") in ix.detail, ix.detail

    window = true_end - 40_000_000

    def times(path):
        with open(path, "rb") as fh:
            return [m.log_time for _, _, m in make_reader(fh).iter_messages(starting_at=window, ending_at=true_end)]

    shown, held = times(forged), times(clean)
    assert held and min(held) == window and len(shown) < len(held)      # the chunk's messages of the window …
    missing = sorted(set(held) - set(shown))
    assert missing and max(missing) <= true_end          # … are not shown: the reader skipped the chunk


def test_statistics_message_count_changed(clean, tmp_path):
    """(d) Statistics claim one message more than the chunks hold."""
    st = make_reader(open(clean, "rb")).get_summary().statistics

    def edit(rec):
        if isinstance(rec, Statistics):
            rec.message_count += 1

    forged = _reassemble(clean, tmp_path / clean.name, summary_edit=edit)
    ix = _only_indexes_fail(forged)
    assert ix.detail == f"Statistics message_count {st.message_count + 1}, the file holds {st.message_count}"
    proc = run_twin("verify", str(forged))
    assert proc.returncode == 1 and "FAIL indexes" in proc.stdout, proc.stdout + proc.stderr


def test_channel_message_counts_and_dropped_index_records(clean, tmp_path):
    """A channel's count in the Statistics moved to another; one chunk's MessageIndex records all dropped (with
    its ChunkIndex listing none, as a log without them would)."""
    def edit(rec):
        if isinstance(rec, Statistics):
            ids = sorted(rec.channel_message_counts)
            rec.channel_message_counts[ids[0]] += 1
            rec.channel_message_counts[ids[1]] -= 1

    ix = _only_indexes_fail(_reassemble(clean, tmp_path / "a.mcap", summary_edit=edit))
    assert ix.detail.startswith("Statistics channel_message_counts "), ix.detail
    last = max(make_reader(open(clean, "rb")).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    gone = set(last.message_index_offsets.values())

    def drop_data(off, op, body):
        return None if off in gone else body

    def drop_summary(rec):
        if isinstance(rec, ChunkIndex) and rec.message_start_time == last.message_start_time:
            rec.message_index_offsets, rec.message_index_length = {}, 0

    ix = _only_indexes_fail(_reassemble(clean, tmp_path / "b.mcap", drop_data, drop_summary))
    assert "no MessageIndex records, while 4 of the 5 chunks have them" in ix.detail, ix.detail


def test_a_forged_index_fails_the_audit(clean, tmp_path):
    """The audit verifies first: a log failing ``indexes`` is a MISMATCH (without the re-execution: cheap)."""
    from twin.runner.logtools.audit import audit

    folder = tmp_path / "run"
    shutil.copytree(clean.parent, folder)
    target = folder / clean.name

    def edit(rec):
        if isinstance(rec, Statistics):
            rec.message_end_time += 1

    _reassemble(clean, target, summary_edit=edit)
    out = audit(target, resimulate=False)
    assert not out["ok"] and out["verdict"] == "MISMATCH"
    assert [f.split(":")[0] for f in out["verify_failures"]] == ["indexes"], out["verify_failures"]
    assert "Statistics message_end_time" in out["verify_failures"][0]


def test_a_channel_renamed_only_in_the_summary(clean, tmp_path):
    """The summary's copy of a Channel record gives its id another topic (of the same length, so no offset
    moves): an indexed reader, which takes the channels from the summary, shows the data under that name."""
    first = next(ch for ch in make_reader(open(clean, "rb")).get_summary().channels.values())
    renamed = first.topic.upper() if first.topic.upper() != first.topic else first.topic[::-1]

    def edit(rec):
        if isinstance(rec, Channel) and rec.id == first.id:
            rec.topic = renamed

    forged = _reassemble(clean, tmp_path / clean.name, summary_edit=edit)
    with open(forged, "rb") as fh:
        assert make_reader(fh).get_summary().channels[first.id].topic == renamed   # what a viewer would list
    ix = _only_indexes_fail(forged)
    assert ix.detail.startswith("record at byte ") and \
        f"a Channel record redefines channel {first.id}: topic {renamed!r} (first {first.topic!r})" in ix.detail, \
        ix.detail
