"""``twin commands``, ``twin validate`` and ``twin shadow``: the twin beside a real table (issue 16; the work is
in ``twin.runner.field``). ``twin shadow --opcua`` is in ``twin.cli.opcua``."""
from __future__ import annotations

import sys
from pathlib import Path

from .options import (EXIT_OK, BadInput, bounded, checked, existing_file, live_sink, print_json, rerun_url,
                      serve_address, shadow_settings, table_model)


def cmd_commands(args) -> int:
    import math

    import numpy as np

    from ..runner.field.commands import COLUMNS, command_rows, csv_cells, load_targets_csv

    given = [args.targets is not None, args.design is not None, args.pitch is not None or args.roll is not None]
    if sum(given) != 1:
        raise BadInput("give exactly one of --targets FILE, --design N, or --pitch DEG --roll DEG")
    if args.csv and args.json:
        raise BadInput("give --csv OUT or --json, not both")
    if not (math.isfinite(args.payload) and 0.0 <= args.payload <= 1e5):
        raise BadInput(f"--payload: {args.payload!r} must be a finite mass in [0, 100000] kg")
    model = table_model(args)
    if args.targets is not None:
        targets = load_targets_csv(Path(args.targets))
    elif args.design is not None:
        from ..runner.experiments.campaign import design_targets_deg

        try:
            targets = design_targets_deg(args.design, model.table)[0]
        except ValueError as exc:
            raise BadInput(f"--design: {exc}") from None
    else:
        if args.pitch is None or args.roll is None:
            raise BadInput("--pitch and --roll go together")
        if not (abs(args.pitch) <= 90.0 and abs(args.roll) <= 90.0):
            raise BadInput(f"--pitch/--roll must be finite angles within ±90 deg, got {args.pitch:g}, {args.roll:g}")
        targets = np.array([[args.pitch, args.roll]])
    rows = command_rows(targets, model, args.mode, args.payload)
    refused = sum(r["status"] != "ok" for r in rows)
    if args.json:
        print_json({"mode": args.mode, "payload_kg": args.payload, "model": model.as_dict(), "targets": rows,
                     "refused": refused})
    elif args.csv:
        from ..runner.outputs.outfiles import atomic_write_csv

        atomic_write_csv(Path(args.csv), list(COLUMNS), [csv_cells(r) for r in rows])
        print(f"wrote {len(rows)} targets ({refused} refused) to {args.csv}")
    else:
        print(",".join(COLUMNS))
        for r in rows:
            print(",".join(str(c) for c in csv_cells(r)))
    for r in rows:
        if r["status"] != "ok":
            print(f"twin: target {r['target']} ({r['target_pitch_deg']:+g}, {r['target_roll_deg']:+g}) deg refused: "
                  f"{r['reason']}", file=sys.stderr)
    return EXIT_OK


def cmd_validate(args) -> int:
    from ..runner.field.validate import human_text, load_measured_csv, run_validate

    checked("--bootstrap", args.bootstrap, "validate --bootstrap")
    rows = load_measured_csv(Path(args.measured))
    result = run_validate(rows, args.baseline, args.bootstrap, args.seed, Path(args.out) if args.out else None)
    if args.json:
        print_json(result)
    else:
        print("\n".join(human_text(result)))
        if args.out:
            print(f"wrote {args.out}/validation.json and {len(result['figures'])} figures")
    return EXIT_OK


def cmd_shadow(args) -> int:
    if getattr(args, "opcua", None):      # live from a controller's OPC UA server
        from .opcua import cmd_shadow_opcua

        return cmd_shadow_opcua(args)
    from ..runner.field.shadow import human_text, read_record, record_from_log, run_shadow, write_record

    if args.export_record:
        if args.record or args.identified:
            raise BadInput("--export-record LOG.mcap OUT takes no RECORD or --identified")
        log, out = (Path(p) for p in args.export_record)
        if out.resolve() == log.resolve():
            raise BadInput("--export-record: OUT must be a new file, not the log itself")
        if args.rate is not None and not args.rate >= 10.0:
            raise BadInput(f"--rate: {args.rate!r} Hz; a record needs >= 10 Hz")
        rec = record_from_log(log, args.rate)
        write_record(out, rec)
        print(f"wrote {rec.n} samples at {1.0 / rec.step_s:.4g} Hz to {out}")
        return EXIT_OK
    if not args.record:
        raise BadInput("give a RECORD.(csv|mcap), or --export-record LOG.mcap OUT.csv")
    settings = shadow_settings(args)
    args.delta_r4 = args.delta_r5 = None
    model = table_model(args)
    live = factory = _shadow_live(args) if args.live or args.connect or args.serve is not None else None
    try:
        if args.follow:
            rec = _follow(args, model, settings, live)
            live = None       # the live view went along with the follow
        else:
            rec = read_record(Path(args.record), model.table)
        from ..runner.session.twin_system import ensure_fmus

        out = None if args.no_log else Path(args.out or Path("logs") / "shadow" / Path(args.record).stem)
        result = run_shadow(rec, model, settings, out, ensure_fmus()["SwingTable"],
                            reference_given=bool(args.identified), live=live)
    finally:
        if factory is not None:     # a served stream's server ends with the command, whatever happened
            factory.stop()
    if args.json:
        print_json(result)
    else:
        print("\n".join(human_text(result)))
        if out is not None:
            print(f"wrote {', '.join(result['files'])} to {out}")
    return EXIT_OK


def _shadow_live(args):
    """``twin shadow --live``: the shadow recording streamed while the twin runs beside the record."""
    from ..runner.live.live import shadow_live_stream

    sink = live_sink(args)
    try:
        make = shadow_live_stream(sink, warn=lambda msg: print(f"twin: {msg}", file=sys.stderr, flush=True),
                                  linger_s=args.serve_linger)
    except RuntimeError as exc:
        raise BadInput(str(exc)) from None
    if sink.kind == "serve":
        print(f"twin: live: serving the shadow at {sink.url} (view it: rerun --connect {sink.url})", file=sys.stderr,
              flush=True)
    return make


def _follow(args, model, settings, live=None):
    """``twin shadow --follow``: read the record while it grows, print drift events as they are detected (on
    stderr with --json); the record as read goes on to the offline analysis."""
    from ..runner.field.follow import follow_record

    if not 0 < args.idle_s <= 86400 or not 0.001 <= args.poll_s <= 60:
        raise BadInput(f"--idle-s must be within (0, 86400] s and --poll-s within [0.001, 60] s, got "
                       f"{args.idle_s}, {args.poll_s}")
    path = existing_file(args.record)
    out = sys.stderr if args.json else sys.stdout
    fmu = None
    if live is not None:
        from ..runner.session.twin_system import ensure_fmus

        fmu = ensure_fmus()["SwingTable"]
    rec, st = follow_record(path, model, settings, bool(args.identified), args.idle_s, args.poll_s,
                            say=lambda line: print(line, file=out, flush=True), live=live, fmu_path=fmu)
    why = {"idle": f"no growth for {args.idle_s:g} s", "footer": "the MCAP record was finished",
           "interrupted": "interrupted (Ctrl-C or SIGTERM)"}[st.ended]
    if st.note:
        print(f"twin: warning: {st.note}", file=sys.stderr)
    print(f"twin: followed {path}: {rec.n} samples, {len(st.live_events)} drift event(s) printed live; ended: {why}",
          file=sys.stderr, flush=True)
    return rec


def add_parsers(sub) -> None:
    """``twin commands``, ``twin validate``, ``twin shadow``."""
    from ..core.control import CONTROLLERS

    c = sub.add_parser("commands", help="cylinder set points for a real table's controller, per target pose")
    c.add_argument("--targets", metavar="FILE", help="CSV with columns pitch_deg,roll_deg")
    c.add_argument("--design", type=bounded("design --runs", int), metavar="N",
                   help="the uniform design U_N(N^2) over ±5 deg")
    c.add_argument("--pitch", type=float, metavar="DEG")
    c.add_argument("--roll", type=float, metavar="DEG")
    c.add_argument("--identified", metavar="identification.json", help="written by twin identify --out DIR")
    c.add_argument("--delta-r4", type=float, metavar="MM", help="side difference Δr4 (instead of --identified)")
    c.add_argument("--delta-r5", type=float, metavar="MM", help="side difference Δr5 (instead of --identified)")
    c.add_argument("--mode", choices=list(CONTROLLERS), default="compensated")
    c.add_argument("--payload", type=float, default=0.0, metavar="KG", help="payload for load_aware (default 0)")
    c.add_argument("--csv", metavar="OUT", help="write the set points as CSV here")
    c.add_argument("--json", action="store_true")
    c.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    c.set_defaults(func=cmd_commands)

    v = sub.add_parser("validate", help="the campaign's validation report from a real table's measured poses")
    v.add_argument("measured", metavar="MEASURED.csv")
    v.add_argument("--out", default=None, help="write validation.json and the figures here")
    v.add_argument("--json", action="store_true")
    v.add_argument("--baseline", default="linear", help="controller the reductions compare against (default linear)")
    v.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    v.add_argument("--bootstrap", type=int, default=2000, metavar="N", help="bootstrap replicates (default 2000)")
    v.set_defaults(func=cmd_validate)

    s = sub.add_parser("shadow", help="run the twin beside a real table's record: residuals, Δr tracking, drift")
    s.add_argument("record", nargs="?", metavar="RECORD.(csv|mcap)")
    s.add_argument("--identified", metavar="identification.json", help="written by twin identify --out DIR")
    s.add_argument("--out", default=None,
                   help="write shadow.json, shadow.mcap, shadow.rrd, shadow.png here (default logs/shadow/<record>)")
    s.add_argument("--no-log", action="store_true", help="write nothing (no MCAP log, recording, plot)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--drift-mm", type=float, default=0.02, help="drift threshold beyond the 95%% CI [mm] (0.02)")
    s.add_argument("--window", type=int, default=8, metavar="N", help="settled poses per estimate (default 8)")
    s.add_argument("--settle-tol-mm", type=float, default=0.02, help="stroke band of a settled pose [mm] (0.02)")
    s.add_argument("--dwell-s", type=float, default=0.2, help="minimum duration of a settled pose [s] (0.2)")
    s.add_argument("--block-s", type=float, default=5.0, help="residual statistics per block of this length [s]")
    s.add_argument("--live", action="store_true",
                   help="stream the shadow recording to Rerun while the twin runs (a new viewer when a display "
                        "exists, else a gRPC server on 127.0.0.1:9876)")
    s.add_argument("--connect", default=None, metavar="URL", type=rerun_url, help="with --live: a running viewer")
    s.add_argument("--serve", nargs="?", const="", default=None, metavar="ADDR", type=serve_address,
                   help="with --live: serve over gRPC on ADDR (default 127.0.0.1:9876)")
    s.add_argument("--serve-linger", type=float, default=1.0, metavar="S",
                   help="with --serve: keep serving S seconds after the run (1)")
    s.add_argument("--follow", action="store_true",
                   help="RECORD is still being written: process samples as they arrive, print drift events when "
                        "detected, end when it stops growing for --idle-s (or on Ctrl-C)")
    s.add_argument("--idle-s", type=float, default=5.0, metavar="S", help="with --follow: end after S s without "
                                                                          "growth (default 5)")
    s.add_argument("--poll-s", type=float, default=0.1, metavar="S", help="with --follow: poll every S s (0.1)")
    s.add_argument("--export-record", nargs=2, metavar=("LOG.mcap", "OUT"),
                   help="export a twin run's log as a record (OUT .csv or .mcap) and exit")
    s.add_argument("--rate", type=float, default=None, metavar="HZ", help="with --export-record: decimate to HZ")
    s.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    s.set_defaults(func=cmd_shadow)
