"""A forger's toolkit for the tests: rewrite a real log as a complete, valid MCAP file with the plain ``mcap``
writer, changing messages, metadata or attachments, and re-hash everything a hash protects (the ``artifacts``
metadata, ``run_end.report_sha256``, the manifest), so that only checks that recompute the claims can see it."""
import hashlib
import json
import shutil
import struct
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from twin.log.fastreader import decompress
from twin.log.mcap_log import manifest_path


def raw_messages(path):
    """(channel id, sequence, log time, publish time, data) of every message, chunk by chunk."""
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


def message_class(path, topic):
    """The protobuf class of ``topic``'s messages, from the log's own schema."""
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=[topic]):
            return type(msg)


def rewrite(src: Path, dst: Path, message=None, metadata=None, attachment=None, extra_metadata=None) -> Path:
    """Copy ``src`` to ``dst`` record by record with mcap's ``Writer``. ``message(topic, seq, log_time, data)``
    returns None (drop the message) or (seq, log_time, data); ``metadata(name, dict)`` and
    ``attachment(name, data)`` return the new value; ``extra_metadata``: records to add. Then every hash is
    recomputed: artifacts, run_end.report_sha256, the manifest (sha256, bytes, artifacts, report_sha256)."""
    src, dst = Path(src), Path(dst)
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        metas = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        atts = [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
    if attachment is not None:
        atts = [(n, mt, attachment(n, d)) for n, mt, d in atts]
    hashes = {n: hashlib.sha256(d).hexdigest() for n, _, d in atts}
    report_sha = hashes.pop("report.json", None)
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start(profile="", library="a forger")
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for cid, c in summary.channels.items()}
        end = None
        for name, meta in metas + list(extra_metadata or []):
            if metadata is not None:
                meta = metadata(name, meta)
            if name == "artifacts":
                meta = {k: hashes[k] for k in meta if k in hashes}
            if name == "run_end":
                end = meta
                continue
            w.add_metadata(name, meta)
        for name, media, data in atts:
            if name != "report.json":
                w.add_attachment(0, 0, name, media, data)
        for cid, seq, log_time, pub, data in raw_messages(src):
            if message is not None:
                got = message(summary.channels[cid].topic, seq, log_time, data)
                if got is None:
                    continue
                seq, log_time, data = got
                pub = log_time
            w.add_message(cids[cid], log_time, data, pub, seq)
        for name, media, data in atts:
            if name == "report.json":
                w.add_attachment(0, 0, name, media, data)
        if end is not None:
            if report_sha:
                end["report_sha256"] = report_sha
            w.add_metadata("run_end", end)
        w.finish()
    manifest = json.loads(manifest_path(src).read_text())
    manifest.update(sha256=hashlib.sha256(dst.read_bytes()).hexdigest(), bytes=dst.stat().st_size,
                    artifacts=hashes, report_sha256=report_sha)
    manifest_path(dst).write_text(json.dumps(manifest))
    return dst


def copy_log(src: Path, folder: Path, with_signature: bool = True) -> Path:
    """The log, its manifest and (``with_signature``) its signature in ``folder``."""
    from twin.log.signing import signature_path

    dst = Path(folder) / Path(src).name
    shutil.copyfile(src, dst)
    shutil.copyfile(manifest_path(src), manifest_path(dst))
    if with_signature and signature_path(src).exists():
        shutil.copyfile(signature_path(src), signature_path(dst))
    return dst


def report_change(fn):
    """An ``attachment`` function applying ``fn`` to the parsed report.json."""
    def change(name, data):
        if name != "report.json":
            return data
        r = json.loads(data)
        fn(r)
        return json.dumps(r, indent=2).encode()
    return change
