"""The run's log of a live stream: every sample the shadow uses, as it comes, on ``/record`` (the record format of
``twin shadow``: protobuf ``hltst.TableRecord``, log time = ``time_s`` in ns).

Written without chunks (each message is a top-level MCAP record) and flushed after each batch, so a command
that is killed leaves every sample written so far readable: ``twin shadow --follow`` reads such a file as it
is, ``twin verify --recover`` makes it a complete log. ``close()`` writes the summary and footer. Knows MCAP and
the record's columns only.
"""
from __future__ import annotations

from pathlib import Path

from ..field.shadow import RECORD_COLUMNS, RECORD_MESSAGE, RECORD_PACKAGE, RECORD_PROTO, RECORD_TOPIC


class RecordLog:
    """``write(row)`` (``RECORD_COLUMNS`` order), ``flush()``, ``close()``."""

    def __init__(self, path: Path, metadata: dict | None = None):
        from mcap.writer import CompressionType, Writer

        from ...log.proto import RecordEncoder, file_descriptor, file_descriptor_set

        self.path = Path(path)
        self.fh = open(self.path, "wb")
        try:
            self.w = Writer(self.fh, compression=CompressionType.NONE, use_chunking=False)
            self.w.start(profile="", library="hltst-twin")
            if metadata:
                self.w.add_metadata("stream", {k: str(v) for k, v in metadata.items()})
            sid = self.w.register_schema(f"{RECORD_PACKAGE}.{RECORD_MESSAGE}", "protobuf",
                                         file_descriptor_set(file_descriptor(RECORD_MESSAGE, list(RECORD_COLUMNS),
                                                                             package=RECORD_PACKAGE)))
            self.cid = self.w.register_channel(RECORD_TOPIC, "protobuf", sid)
            self.fh.flush()
        except BaseException:
            self.fh.close()
            raise
        self.enc = RecordEncoder(len(RECORD_COLUMNS))
        self.n = 0
        self.closed = False

    def write(self, row) -> None:
        t_ns = int(round(row[0] * 1e9))
        self.w.add_message(self.cid, log_time=t_ns, data=self.enc.encode(row), publish_time=t_ns, sequence=self.n)
        self.n += 1

    def flush(self) -> None:
        self.fh.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.w.add_attachment(create_time=0, log_time=0, name="proto/hltst/TableRecord.proto",
                                  media_type="text/x-protobuf", data=RECORD_PROTO.encode())
            self.w.finish()
        finally:
            self.fh.close()
