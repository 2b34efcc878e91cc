"""Live Rerun stream of a running co-simulation: the recording ``twin replay`` makes from a finished log, sent to
a viewer while the run goes on.

``LiveStream`` is one more observer of the master (as the MCAP logger is). The run loop only copies: at each
step it decides with integer arithmetic whether the step is kept (the first step of every 1/``rate_hz``
interval of the log-time grid, as ``replay.Decimator`` with ``rate_hz``; the run's last step is always sent),
copies a kept step's ``master.values`` into a small batch, and hands full batches, events and session starts to
a bounded queue without waiting (``put_nowait``). A sender thread turns them into Rerun calls: every field of
every instance as a scalar series under the instance's entity root, the /tf transforms, /events as TextLog,
/params/<instance> per session, the metadata as /run, and the caller's scene (``scene.start``, ``scene.batch``
and ``scene.full_rate`` for the fields the scene watches at every step) — the entity paths, timeline and
values of ``replay.write_recording``. When the queue is full (a viewer that does not keep up) an item is
dropped and counted; a sink that fails (a viewer closed mid-run, a server that never answers) is reported once
and the rest is drained and counted as dropped: the run is never stopped, failed or held back by the viewer.
MCAP logging is a separate observer and is not touched.

Knows Rerun and the master's observer interface, nothing of the table.
"""
from __future__ import annotations

import queue
import socket
import subprocess
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..mcap_log import LEVELS
from .replay import LOG_LEVELS, Batch, metadata_markdown, time_column

#: items (row batches, events, session starts) the queue holds before it drops
QUEUE_ITEMS = 256
#: a row batch is handed over when it holds this many kept steps or is this old [s] (wall clock), whichever comes
#: first: few large Rerun calls (a call per entity and batch) and at most ~0.25 s of delay in the viewer
BATCH_ROWS = 200
BATCH_AGE_S = 0.25
#: how long ``close`` waits for the sender to hand the end of the stream to the sink [s]
CLOSE_TIMEOUT_S = 10.0
#: how long the end of the stream may take to reach the sink, and a TCP probe of a viewer's address [s]
FLUSH_TIMEOUT_S = 2.0
PROBE_TIMEOUT_S = 1.0
#: how long ``--serve`` waits for its gRPC server to listen [s]
SERVE_TIMEOUT_S = 15.0


@dataclass
class Sink:
    """Where the stream goes: ``kind`` "spawn" (a new viewer), "connect" (``url`` of a running viewer or
    server) or "serve" (a gRPC server on ``host``:``port``, started for the run; viewers connect to ``url``)."""

    kind: str
    url: str | None = None
    host: str = "127.0.0.1"
    port: int = 9876


def parse_serve_address(text: str | None) -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``HOST`` (port 9876); default 127.0.0.1:9876. ValueError on anything else."""
    host, port = "127.0.0.1", 9876
    if text:
        text = text.strip()
        if text.isdigit():
            port = int(text)
        elif text.count(":") == 1:
            host, p = text.split(":")
            if not p.isdigit():
                raise ValueError(f"--serve: port {p!r} is not a number")
            port = int(p)
        elif ":" not in text:
            host = text
        else:
            raise ValueError(f"--serve: {text!r} is not PORT, HOST or HOST:PORT")
        if not host or any(c.isspace() for c in host):
            raise ValueError(f"--serve: {text!r} names no host")
    if not 1 <= port <= 65535:
        raise ValueError(f"--serve: port {port} is not within [1, 65535]")
    return host, port


def start_server(host: str, port: int, memory_limit: str = "1GiB") -> subprocess.Popen:
    """A ``rerun --serve-grpc`` proxy bound to ``host``:``port`` (the SDK's own server binds every interface);
    it buffers up to ``memory_limit`` for viewers that connect late. Returns once it listens; RuntimeError if it
    does not within ``SERVE_TIMEOUT_S``."""
    import shutil

    exe = shutil.which("rerun")
    if exe is None:
        raise RuntimeError("--serve needs the rerun binary (pip install rerun-sdk) on PATH")
    proc = subprocess.Popen([exe, "--serve-grpc", "--bind", host, "--port", str(port), "--server-memory-limit",
                             memory_limit], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + SERVE_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace").strip().splitlines()
            raise RuntimeError(f"--serve {host}:{port}: the gRPC server stopped: {err[-1] if err else proc.returncode}")
        try:
            with socket.create_connection((host if host not in ("0.0.0.0", "::") else "127.0.0.1", port), 0.2):
                return proc
        except OSError:
            time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"--serve {host}:{port}: the gRPC server did not listen within {SERVE_TIMEOUT_S:g} s")


def _host_port(url: str) -> tuple[str, int] | None:
    """(host, port) of a rerun+http(s):// or rerun:// URL, None when it names no port."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url.replace("rerun+", "", 1))
        return (parts.hostname, parts.port) if parts.hostname and parts.port else None
    except ValueError:
        return None


class LiveStream:
    """Master observer streaming the replay recording to ``sink`` (see the module docstring).

    ``entity_root``: instance → entity path (default /fmu/<instance>; None: columns to the scene only);
    ``scene``: the replay scene (``start``, ``batch``, ``full_rate`` with ``full_rate_fields`` = {instance:
    (field, …)} watched at every step); ``transforms``: (parent, child, fn(rows, master) → (translation,
    quaternions)) as the logger's; ``metadata``: a callable of the master giving the log's metadata records at the
    first session start (its run's ``run_id`` is the recording id unless one is given), ``final_metadata`` one giving them at the end (e.g. read from the finished log)."""

    status_key = "live"

    def __init__(self, sink: Sink, entity_root: dict, scene=None, blueprint=None, transforms=(), metadata=None,
                 final_metadata=None, application_id: str = "hltst-twin", recording_id: str | None = None,
                 rate_hz: float | None = 100.0, warn=None, server: subprocess.Popen | None = None,
                 linger_s: float = 0.0, extra_instances: dict | None = None):
        if rate_hz is not None and not (rate_hz > 0 and np.isfinite(rate_hz)):
            raise ValueError("the live rate must be a positive number of Hz")
        self.sink, self.entity_root, self.scene, self.blueprint = sink, dict(entity_root), scene, blueprint
        self.transforms = list(transforms)
        self.metadata, self.final_metadata = metadata, final_metadata
        self.application_id, self.recording_id = application_id, recording_id
        self.period_ns = int(round(1e9 / rate_hz)) if rate_hz is not None else None   # None: every step
        self.rate_hz = float(rate_hz) if rate_hz is not None else None
        self.extra = dict(extra_instances or {})   # instance -> (fields, fn(master) -> values): not in the master
        self.warn = warn
        self.server = server
        self.linger_s = float(linger_s)     # a served stream stays up this long after the run (late viewers)
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_ITEMS)
        self._thread = None
        self._master = None
        self._layout = None
        self._rows = None
        self._times: list = []
        self._last_bucket = None
        self._last_kept_ns = None
        self._batch_t0 = time.perf_counter()
        self._watch = []             # (instance, field, index, last value)
        self.counts = {"rows_kept": 0, "rows_sent": 0, "rows_dropped": 0, "items_dropped": 0, "events": 0}
        self.error = None
        self._closed = False
        self._closing = False
        self._close_deadline = 0.0

    # -- run loop side: copy and hand over, never wait ---------------------------------------------------
    def _put(self, item, rows: int = 0) -> None:
        try:
            if self._closing:     # the end of the stream waits (bounded) for room: the run is over
                self._queue.put(item, timeout=max(0.0, self._close_deadline - time.monotonic()))
            else:
                self._queue.put_nowait(item)
        except queue.Full:
            self.counts["items_dropped"] += 1
            self.counts["rows_dropped"] += rows

    def _t_ns(self, master) -> int:
        return int(round((master.time_offset_s + master.time_s) * 1e9))

    def on_start(self, master) -> None:
        first = self._master is None
        if first:
            self._layout = {name: (off, list(fields)) for name, (off, fields) in master.layout.items()}
            width = master.n_recorded
            for name, (fields, _) in self.extra.items():
                self._layout[name] = (width, list(fields))
                width += len(fields)
            self._rows = np.zeros((BATCH_ROWS, width))
            self._n_master = master.n_recorded
            watched = getattr(self.scene, "full_rate_fields", {})
            self._watch = [[inst, f, master.index(inst, f), None] for inst, fs in watched.items()
                           if inst in master.layout for f in fs]
            meta = self.metadata(master) if self.metadata is not None else {}
            if self.recording_id is None:
                self.recording_id = meta.get("run", {}).get("run_id")
            self._thread = threading.Thread(target=self._send_loop, name="twin-live", daemon=True)
            self._thread.start()
            self._put(("start", meta))
        self._master = master
        t_ns = self._t_ns(master)
        params = []
        for name in master.order:
            items = [(p, float(v)) for p, v in sorted(master.parameters[name].items())
                     if isinstance(v, (int, float)) and not isinstance(v, bool)]
            params.append((name, "\n".join(f"{k} = {v!r}" for k, v in items)))
        self._put(("params", t_ns, params))
        if first:
            self.on_step(master)      # the log's step 0: the initial state

    def on_step(self, master) -> None:
        t_ns = int(round((master.time_offset_s + master.time_s) * 1e9))
        values = master.values
        for w in self._watch:
            v = values[w[2]]
            if v != w[3]:
                w[3] = float(v)
                self._put(("full_rate", w[0], w[1], t_ns, w[3]))
        if self.period_ns is not None:
            bucket = t_ns // self.period_ns
            if bucket == self._last_bucket:
                return
            self._last_bucket = bucket
        self._keep(t_ns, values)

    def _keep(self, t_ns: int, values, hand_over: bool = True) -> None:
        k = len(self._times)
        row = self._rows[k]
        row[:self._n_master] = values
        for name, (fields, fn) in self.extra.items():
            off = self._layout[name][0]
            row[off:off + len(fields)] = fn(self._master)
        self._times.append(t_ns)
        self._last_kept_ns = t_ns
        self.counts["rows_kept"] += 1
        if hand_over and (k + 1 >= BATCH_ROWS or time.perf_counter() - self._batch_t0 >= BATCH_AGE_S):
            self._flush_rows(False)

    def _flush_rows(self, last: bool) -> None:
        k = len(self._times)
        if not k:     # nothing new (the run's last step was the last one kept, and was sent)
            return
        item = ("rows", np.array(self._times, dtype=np.int64), self._rows[:k].copy(), last, self._master)
        self._times = []
        self._batch_t0 = time.perf_counter()
        self._put(item, k)

    def on_event(self, master, level: str, message: str, source: str = "master") -> None:
        if self._master is None:
            return
        self.counts["events"] += 1
        self._put(("event", self._t_ns(master), LOG_LEVELS.get(LEVELS.get(level, 2), "INFO"), message))

    def on_end(self, master, status: str) -> None:
        self.on_event(master, "info" if status == "ok" else "error", f"session end: {status}")

    def close(self, status: str = "ok") -> None:
        """The run is over: send its last step, the final metadata, and wait (bounded) for the sender."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._master is not None:
                self._finish()
        finally:
            self._stop_server()

    def _finish(self) -> None:
        self._closing, self._close_deadline = True, time.monotonic() + CLOSE_TIMEOUT_S
        m = self._master
        t_ns = self._t_ns(m)
        if t_ns != self._last_kept_ns:     # the run's last step, in the batch marked last (the scene draws it)
            if len(self._times) >= BATCH_ROWS:
                self._flush_rows(False)
            self._keep(t_ns, m.values, hand_over=False)
        elif not self._times:              # kept and handed over already: the scene gets it once more, as last
            self._keep(t_ns, m.values, hand_over=False)
            self.counts["rows_kept"] -= 1
            item = ("scene_last", np.array(self._times, dtype=np.int64), self._rows[:1].copy(), True, m)
            self._times = []
            self._put(item)
        self._flush_rows(True)
        meta = None
        if self.final_metadata is not None:
            try:
                meta = self.final_metadata()
            except Exception as exc:   # the log could not be read back: keep the start's metadata
                self._note(f"the final metadata could not be read ({type(exc).__name__}: {exc})")
        self._put(("end", meta))
        self._thread.join(max(0.1, self._close_deadline - time.monotonic()))
        if self._thread.is_alive():
            self._note(f"the viewer did not take the end of the stream within {CLOSE_TIMEOUT_S:g} s")

    def _stop_server(self) -> None:
        if self.server is not None:
            if self.linger_s > 0 and self.server.poll() is None:
                time.sleep(self.linger_s)
            self.server.terminate()
            try:
                self.server.wait(5)
            except subprocess.TimeoutExpired:
                self.server.kill()

    def status(self) -> dict:
        """``status.json`` key ``live``: sink, URL, rate, rows kept/sent/dropped, queue items dropped, and the
        first sink problem (None when every item reached the sink)."""
        return {"sink": self.sink.kind, "url": self.sink.url, "rate_hz": self.rate_hz, **self.counts,
                "problem": self.error}

    def _note(self, message: str) -> None:
        if self.error is None:
            self.error = message
            if self.warn is not None:
                self.warn(f"warning: live stream: {message}; the run goes on")

    # -- sender thread ----------------------------------------------------------------------------------
    def _open(self):
        import rerun as rr

        rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        rec.set_log_time_enabled(False)     # one timeline, sim_time, as in a replay
        if self.sink.kind == "spawn":
            rec.spawn(default_blueprint=self.blueprint)
        else:
            where = _host_port(self.sink.url)
            if where is not None:     # nothing listening: do not let the SDK buffer and retry for the whole run
                try:
                    socket.create_connection(where, PROBE_TIMEOUT_S).close()
                except OSError as exc:
                    raise ConnectionError(f"nothing listens at {self.sink.url} ({exc.strerror or exc})") from None
            rec.connect_grpc(self.sink.url, default_blueprint=self.blueprint)
        return rec

    def _send_loop(self) -> None:
        rec = None
        try:
            rec = self._open()
        except Exception as exc:
            self._note(f"cannot reach the viewer ({type(exc).__name__}: {exc})")
        while True:
            item = self._queue.get()
            kind = item[0]
            if rec is not None:
                try:
                    self._send(rec, item)
                except Exception as exc:
                    self._note(f"the viewer went away ({type(exc).__name__}: {exc})")
                    rec = None
            if rec is None and kind == "rows":
                self.counts["rows_dropped"] += len(item[1])
            if kind == "end":
                break
        if rec is not None:
            try:
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except Exception as exc:
                self._note(f"the end of the stream did not reach the viewer ({type(exc).__name__}: {exc})")
                return        # no disconnect: the SDK would wait for a connection once more
            try:
                rec.disconnect()
            except Exception as exc:
                self._note(f"the stream did not end cleanly ({type(exc).__name__}: {exc})")

    def _send(self, rec, item) -> None:
        import rerun as rr

        kind = item[0]
        if kind == "start" or (kind == "end" and item[1] is not None):
            rec.log("/run", rr.TextDocument(metadata_markdown(item[1]), media_type=rr.MediaType.MARKDOWN), static=True)
            if kind == "start" and self.scene is not None:
                self.scene.start(rec, item[1])
        elif kind == "params":
            _, t_ns, params = item
            rec.set_time("sim_time", duration=np.timedelta64(int(t_ns), "ns"))
            for name, text in params:
                rec.log(f"/params/{name}", rr.TextDocument(text))
        elif kind == "event":
            _, t_ns, level, message = item
            rec.send_columns("/events", indexes=[time_column([t_ns])],
                             columns=rr.TextLog.columns(text=[message], level=[level]))
        elif kind == "full_rate":
            _, inst, field_name, t_ns, value = item
            self.scene.full_rate(rec, inst, np.array([t_ns], dtype=np.int64), {field_name: np.array([value])})
        elif kind in ("rows", "scene_last"):
            _, times, rows, last, master = item
            tc = time_column(times)
            batch = Batch({}, last)
            for inst, (off, names) in self._layout.items():
                cols = {n: rows[:, off + j] for j, n in enumerate(names)}
                root = self.entity_root.get(inst, f"/fmu/{inst}")
                if root is not None and kind == "rows":
                    for name, values in cols.items():
                        rec.send_columns(f"{root}/{name}", indexes=[tc], columns=rr.Scalars.columns(scalars=values))
                batch.fmu[inst] = (times, cols)
            for parent, child, fn in self.transforms if kind == "rows" else ():
                translation, rotation = fn(rows, master)
                k = len(times)
                rec.send_columns(f"/{parent}/{child}", indexes=[tc], columns=rr.Transform3D.columns(
                    translation=np.broadcast_to(np.asarray(translation, dtype=float), (k, 3)),
                    quaternion=np.broadcast_to(np.asarray(rotation, dtype=float), (k, 4))))
            if self.scene is not None:
                self.scene.batch(rec, batch)
            if kind == "rows":
                self.counts["rows_sent"] += len(times)
