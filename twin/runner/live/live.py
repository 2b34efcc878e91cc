"""The live view of a run (``twin run|campaign --live``): ``twin.log.rerun.live.LiveStream`` with the table's replay
scene, entity roots, /tf and blueprint, so that the live recording is the one ``twin replay`` makes of the log
(the blueprint's plots follow the run instead of spanning a known end)."""
from __future__ import annotations

from pathlib import Path

from ...log.rerun.live import LiveStream, Sink, parse_serve_address, start_server
from ..outputs.logsetup import table_transform
from ..logtools.replay_scene import DEFAULT_RATE_HZ, ENTITY_ROOT, Scene, blueprint, has_display


def _logger_of(master):
    """The run's MCAP logger among the master's observers (None with --no-log)."""
    from ...log.mcap_log import McapLogger

    return next((o for o in master.observers if isinstance(o, McapLogger)), None)


def choose_sink(connect: str | None, serve: str | None, serve_given: bool) -> Sink:
    """``--connect URL``; ``--serve [ADDR]``; else a spawned viewer when a display exists, else a server on
    127.0.0.1:9876. ValueError for a bad address."""
    if connect:
        if not connect.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(f"--connect: {connect!r} is not a Rerun gRPC URL (rerun+http://HOST:PORT/proxy)")
        return Sink("connect", connect)
    if serve_given or not has_display():
        host, port = parse_serve_address(serve)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        return Sink("serve", f"rerun+http://{shown}:{port}/proxy", host, port)
    return Sink("spawn")


def live_stream(sink: Sink, warn=None, rate_hz: float = DEFAULT_RATE_HZ, linger_s: float = 1.0,
                table=None) -> LiveStream:
    """The observer for a run; for a "serve" sink its gRPC server is started now (RuntimeError if it cannot).
    ``table``: the run's ``TableSpec`` (the 3-D scene's dimensions; None: the default table)."""
    server = start_server(sink.host, sink.port) if sink.kind == "serve" else None
    paths: list = []
    metadata, final_metadata = _logger_metadata(paths), _final_metadata(paths)

    return LiveStream(sink, ENTITY_ROOT, scene=Scene() if table is None else Scene(table), blueprint=blueprint(None),
                      transforms=[("world", "table", table_transform())], metadata=metadata, final_metadata=final_metadata,
                      rate_hz=rate_hz, warn=warn, server=server,
                      linger_s=linger_s)


def shadow_live_stream(sink: Sink, warn=None, linger_s: float = 1.0):
    """For ``twin shadow --live``: a factory ``(record, predicted indices) -> LiveStream`` of the shadow recording
    (``shadow_replay``: /shadow/<axis>/{measured,predicted,residual}_deg, the FMU under /twin/table, every sample)."""
    from ..field.shadow import SHADOW_FIELDS, shadow_values
    from ..field.shadow_replay import ShadowScene, shadow_blueprint

    server = start_server(sink.host, sink.port) if sink.kind == "serve" else None

    def stop() -> None:
        """End the server if no stream took it (the command failed before the twin ran)."""
        if server is not None and server.poll() is None:
            server.terminate()
            server.wait(10)

    def make(rec, pred):
        paths: list = []
        return LiveStream(sink, {"table": "/twin/table", "shadow": None}, scene=ShadowScene(),
                          blueprint=shadow_blueprint(), metadata=_logger_metadata(paths),
                          final_metadata=_final_metadata(paths), rate_hz=None, warn=warn,
                          server=server, linger_s=linger_s,
                          extra_instances={"shadow": (SHADOW_FIELDS, lambda m: shadow_values(rec, pred, m))})
    make.stop = stop
    return make


def _logger_metadata(paths: list | None):
    def metadata(master):
        logger = _logger_of(master)
        if logger is None:
            return {}
        if paths is not None:
            paths.append(logger.path)
        return {"run": {**logger.run_meta, "step_size_s": repr(master.step_s)}, "parameters": logger.parameters,
                "artifacts": dict(getattr(logger, "artifact_hashes", {}))}
    return metadata


def _final_metadata(paths: list):
    """The metadata of the log at ``paths[0]`` once it is finished (``run_end`` included), as a replay reads it."""
    def final_metadata():
        if not paths or not Path(paths[0]).is_file():
            return None
        from mcap.reader import make_reader

        with open(paths[0], "rb") as fh:
            return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    return final_metadata
