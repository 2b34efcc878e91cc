"""The OPC UA commands of ``twin``: ``twin shadow --opcua``, ``twin serve``, ``twin rehearse``
(``twin.runner.opcua``). ``add_parsers(sub)`` adds them to the CLI's parser (the ``--opcua`` options to ``twin
shadow``'s, which hands ``twin shadow --opcua`` over to ``cmd_shadow_opcua``)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from .options import EXIT_OK, BadInput, checked, print_json, shadow_settings, table_model, table_or_default


def _security(args):
    from ..runner.opcua.endpoint import security_from

    return security_from(args.opcua_cert, args.opcua_key, args.opcua_user, trust=args.opcua_trust)


def _endpoint(text: str, option: str, server: bool):
    from ..runner.opcua.endpoint import parse_endpoint

    try:
        return parse_endpoint(text, option, server)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _server_endpoint(args, option: str, text: str):
    from ..runner.opcua.endpoint import check_server_security

    ep = _endpoint(text, option, server=True)
    sec = _security(args)
    check_server_security(ep, sec, option)
    return ep, sec


def _wait_for_signal(duration_s: float = 0.0) -> str:
    """Block until SIGINT/SIGTERM (or ``duration_s`` > 0 has passed); returns how it ended."""
    import signal
    import threading

    got = threading.Event()
    why = []

    def handler(signum, frame):
        why.append(signal.Signals(signum).name)
        got.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        got.wait(duration_s if duration_s > 0 else None)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return why[0] if why else f"{duration_s:g} s elapsed"


# -- twin shadow --opcua --------------------------------------------------------------------------------------
def cmd_shadow_opcua(args) -> int:
    from ..runner.session.twin_system import ensure_fmus
    from ..runner.field.shadow import human_text
    from ..runner.opcua.nodemap import load_nodes
    from ..runner.opcua.shadow_stream import ShadowStream, shadow_of_stream, stream_line

    if args.record or args.follow or args.export_record:
        raise BadInput("--opcua takes no RECORD, --follow or --export-record: the controller's server is the record")
    if args.live or args.connect or args.serve is not None:
        raise BadInput("--opcua does not stream to Rerun (--live, --connect, --serve); serve the live values over "
                       "OPC UA with --serve-opcua URL, or replay shadow.rrd afterwards")
    if not args.nodes:
        raise BadInput("--opcua needs --nodes NODES.toml (a node id per record column)")
    settings = shadow_settings(args)
    checked("--idle-s", args.idle_s, "shadow --opcua --idle-s")
    checked("--reconnect-max-s", args.reconnect_max_s, "shadow --opcua --reconnect-max-s")
    args.delta_r4 = args.delta_r5 = None
    model = table_model(args)
    ep = _endpoint(args.opcua, "--opcua", server=False)
    nodemap = load_nodes(Path(args.nodes))
    sec = _security(args)
    serve = _server_endpoint(args, "--serve-opcua", args.serve_opcua) if args.serve_opcua else None
    fmu = ensure_fmus()["SwingTable"] if serve is not None else None    # else built when the stream ends
    out = None
    if not args.no_log:
        out = Path(args.out or Path("logs") / "shadow" / time.strftime("opcua-%Y%m%d-%H%M%S", time.gmtime()))
        out.mkdir(parents=True, exist_ok=True)
    say_to = sys.stderr if args.json else sys.stdout
    log = thread = publisher = None
    try:
        if out is not None:
            from ..runner.opcua.recordlog import RecordLog

            log = RecordLog(out / "record.mcap", {"url": ep.url, "nodes": str(args.nodes)})
        if serve is not None:
            thread, publisher = _start_shadow_server(serve, model, fmu)
            print(f"twin: serving the live shadow at {serve[0].url} (HLTST/Shadow)", file=sys.stderr, flush=True)
        stream = ShadowStream(ep.url, nodemap, sec, model, settings, bool(args.identified), args.idle_s,
                              args.reconnect_max_s, say=lambda line: print(line, file=say_to, flush=True),
                              warn=lambda line: print(line, file=sys.stderr, flush=True), record_log=log,
                              publish=publisher)
        print(f"twin: following {ep.url} ({len(nodemap.nodes)} nodes of {args.nodes})", file=sys.stderr, flush=True)
        st = stream.run()
    finally:
        if log is not None:
            log.close()
        if publisher is not None:
            publisher.close()
        if thread is not None:
            thread.stop()
    print(f"twin: {stream_line(ep.url, st, stream.stream_summary(), args.idle_s)}", file=sys.stderr, flush=True)
    result = shadow_of_stream(stream, st, model, settings, out, fmu or ensure_fmus()["SwingTable"],
                              bool(args.identified))
    if args.json:
        print_json(result)
    else:
        print("\n".join(human_text(result)))
        for g in result["gaps"]:
            print(f"gap: {g['missing']} samples missing between t = {g['start_s']:.3f} s and {g['end_s']:.3f} s")
        if out is not None:
            print(f"wrote {', '.join(result['files'])} to {out}")
    return EXIT_OK


def _start_shadow_server(serve, model, fmu):
    from ..runner.opcua.server import ServerThread, ShadowPublisher, add_hltst, add_shadow

    ep, sec = serve
    nodes = {}

    async def setup(server, ns):
        nodes.update(await add_hltst(server, ns, model))
        nodes.update(await add_shadow(server, ns, nodes["HLTST"]))

    thread = ServerThread(ep, sec, setup)
    _start(thread)
    return thread, ShadowPublisher(thread, nodes, model, fmu)


def _start(thread) -> None:

    thread.start()


# -- twin serve -----------------------------------------------------------------------------------------------
def cmd_serve(args) -> int:
    from ..runner.opcua.server import ServerThread, add_hltst

    ep, sec = _server_endpoint(args, "--opcua", args.opcua)
    model = table_model(args)

    async def setup(server, ns):
        await add_hltst(server, ns, model, args.mode)

    thread = ServerThread(ep, sec, setup)
    _start(thread)
    src = model.source or f"Δr4 {model.delta_r4_mm:+g}, Δr5 {model.delta_r5_mm:+g} mm given"
    print(f"twin: serving HLTST (Commands, Predict, Model; {args.mode}, {src}; table {model.table.name}) at "
          f"{ep.url}{' with Basic256Sha256 SignAndEncrypt' if sec.encrypted else ''}", file=sys.stderr, flush=True)
    try:
        why = _wait_for_signal()
    finally:
        thread.stop()
    print(f"twin: served {ep.url} until {why}", file=sys.stderr)
    return EXIT_OK


# -- twin rehearse --------------------------------------------------------------------------------------------
def cmd_rehearse(args) -> int:
    from ..runner.opcua.rehearse import Rehearsal, parse_sets

    ep, sec = _server_endpoint(args, "--opcua", args.opcua)
    checked("--duration-s", args.duration_s, "rehearse --duration-s")
    table = table_or_default(args)
    settings = parse_sets(args.set, table, args.rate)
    from ..runner.session.twin_system import ensure_fmus

    reh = Rehearsal(ep, sec, table, settings, ensure_fmus(),
                    warn=lambda line: print(line, file=sys.stderr, flush=True))
    reh.start()
    print(f"twin: rehearsing table {table.name} at {ep.url} ({settings.rate_hz:g} samples/s, real time"
          f"{'; ' + settings.wear_text() if settings.wear else ''})", file=sys.stderr, flush=True)
    try:
        why = reh.run(args.duration_s)
    finally:
        reh.stop()
    status = reh.status()
    print(f"twin: rehearsed {status['sim_s']:.3f} s ({status['samples']} samples published, lateness p99 "
          f"{status['lateness_p99_ms']:.2f} ms) until {why}", file=sys.stderr)
    if args.json:
        print_json(status)
    return EXIT_OK


# -- parsers --------------------------------------------------------------------------------------------------
def _security_options(p) -> None:
    p.add_argument("--opcua-cert", metavar="CERT", help="certificate (PEM or DER): Basic256Sha256, SignAndEncrypt")
    p.add_argument("--opcua-key", metavar="KEY", help="the certificate's RSA private key (PEM or DER, unencrypted)")
    p.add_argument("--opcua-user", metavar="NAME", help="user name; the password is read from the environment "
                                                        "variable TWIN_OPCUA_PASSWORD, never from the command line")
    p.add_argument("--opcua-trust", metavar="DIR", help="with --opcua-cert: accept only the peers (clients of a "
                                                        "server, the server of a client) whose certificate is in "
                                                        "DIR (PEM or DER files); without it, any certificate")


def add_parsers(sub) -> None:
    """``twin serve``, ``twin rehearse`` and the ``--opcua`` options of ``twin shadow``."""
    from ..core.control import CONTROLLERS

    s = sub.choices["shadow"]
    g = s.add_argument_group("live over OPC UA (docs/beside-a-real-table.md)")
    g.add_argument("--opcua", metavar="URL", help="shadow the table live: subscribe to the controller's OPC UA "
                                                  "server (opc.tcp://HOST:PORT), end after --idle-s without news")
    g.add_argument("--nodes", metavar="NODES.toml", help="with --opcua: the node id of each record column")
    g.add_argument("--serve-opcua", metavar="URL", help="with --opcua: serve the live residuals and drift events "
                                                        "(and Commands, Predict) over OPC UA here")
    g.add_argument("--reconnect-max-s", type=float, default=2.0, metavar="S",
                   help="with --opcua: the longest wait between reconnection attempts (2)")
    _security_options(g)

    v = sub.add_parser("serve", help="the twin as an OPC UA server: Commands, Predict and the model, for a "
                                     "table's controller and HMI")
    v.add_argument("--opcua", nargs="?", const="", default="", metavar="URL",
                   help="where to listen: opc.tcp://HOST:PORT, HOST:PORT or PORT (default opc.tcp://127.0.0.1:4840)")
    v.add_argument("--identified", metavar="identification.json", help="written by twin identify --out DIR")
    v.add_argument("--delta-r4", type=float, metavar="MM", help="side difference Δr4 (instead of --identified)")
    v.add_argument("--delta-r5", type=float, metavar="MM", help="side difference Δr5 (instead of --identified)")
    v.add_argument("--mode", choices=list(CONTROLLERS), default="compensated", help="Commands' mode (compensated)")
    v.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    _security_options(v)
    v.set_defaults(func=cmd_serve)

    r = sub.add_parser("rehearse", help="a stand-in table over OPC UA: the SwingTable and HydraulicCylinder FMUs at "
                                        "real time, set points in, lengths and angles out")
    r.add_argument("--opcua", nargs="?", const="", default="", metavar="URL",
                   help="where to listen: opc.tcp://HOST:PORT, HOST:PORT or PORT (default opc.tcp://127.0.0.1:4840)")
    r.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="plant.KEY (as a scenario's [plant]), wear.time_s and wear.delta_*_mm (the contour errors "
                        "from then on), start.payload_kg; repeatable")
    r.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="samples published per second (100)")
    r.add_argument("--duration-s", type=float, default=0.0, metavar="S", help="end after S s (0: on Ctrl-C/SIGTERM)")
    r.add_argument("--json", action="store_true", help="print the pace report as JSON at the end")
    _security_options(r)
    r.set_defaults(func=cmd_rehearse)
