"""``twin run`` and ``twin campaign``: one scenario, with the wall-clock pacer and the live Rerun stream when
asked for (the work is in ``twin.runner.experiments.run``)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import RunError
from .options import (EXIT_FAIL, EXIT_OK, BadInput, positive_hz, print_json, realtime_factor, rerun_url,
                      serve_address, sign_key, table_option, live_sink)

DEFAULT_CAMPAIGN = Path(__file__).resolve().parents[1] / "scenarios" / "campaign.toml"


def _load_scenario(path, overrides, table=None):
    from ..runner.experiments.campaign import preflight
    from ..runner.inputs.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(path, overrides, table)
        preflight(scenario)
    except ScenarioError as exc:
        raise BadInput(str(exc)) from None
    except ValueError as exc:
        raise BadInput(f"{path}: {exc}") from None
    return scenario


def _execute(args, scenario) -> int:
    from ..runner.experiments.run import execute, headline

    key = sign_key(args)
    observers = _live_observers(args, scenario.table)    # LiveUnavailable: exit 1 before the run
    try:
        result = execute(scenario, Path(args.out), progress=not args.json and sys.stderr.isatty() or args.progress,
                         log=not args.no_log, fmi=args.fmi, extra_observers=observers, sign_key=key)
    except OSError as exc:  # before the run folder exists (a read-only or full --out): nothing was written
        from ..log.atomic import write_failure

        print(f"twin: error: {write_failure(exc)} (no run folder, so no status.json)", file=sys.stderr)
        return EXIT_FAIL
    finally:
        for obs in observers:   # a live stream's server ends with the run, whatever happened
            getattr(obs, "close", lambda: None)()
    if args.json:
        print_json({"run_id": result.run_id, "run_dir": str(result.run_dir), "status": result.status,
                     "error": result.error, "files": result.files, **result.summary, **result.observed})
    else:
        for line in headline(result.summary):
            print(line)
        for line in _observed_lines(result.observed):
            print(line)
        print(f"{result.status}: {result.run_dir}")
        if result.error:
            print(f"twin: {result.error}", file=sys.stderr)
    return EXIT_OK if result.status == "ok" else EXIT_FAIL



def _live_observers(args, table=None) -> list:
    """The master observers asked for on the command line: the wall-clock pacer (``--realtime``) and the live
    Rerun stream (``--live``)."""
    observers = []
    if getattr(args, "realtime", None) is not None:
        from ..cosim.pacing import Pacer

        observers.append(Pacer(args.realtime, warn=lambda msg: print(f"twin: {msg}", file=sys.stderr, flush=True)))
    if getattr(args, "live", False) or getattr(args, "connect", None) or getattr(args, "serve", None) is not None:
        observers.append(_live_stream(args, table))
    return observers



def _live_stream(args, table=None):
    """The live Rerun stream of ``--live`` / ``--connect URL`` / ``--serve [ADDR]`` (bad address: exit 2; a
    server that cannot start: exit 1, before the run)."""
    from ..runner.live.live import live_stream

    sink = live_sink(args)
    try:
        stream = live_stream(sink, warn=lambda msg: print(f"twin: {msg}", file=sys.stderr, flush=True),
                             rate_hz=args.live_rate, linger_s=args.serve_linger, table=table)
    except RuntimeError as exc:
        raise LiveUnavailable(str(exc)) from None
    if sink.kind == "serve":
        print(f"twin: live: serving the run at {sink.url} (view it: rerun --connect {sink.url})", file=sys.stderr,
              flush=True)
    elif sink.kind == "connect":
        print(f"twin: live: streaming to {sink.url}", file=sys.stderr, flush=True)
    else:
        print("twin: live: streaming to a new Rerun viewer", file=sys.stderr, flush=True)
    return stream


class LiveUnavailable(RunError):
    """The live view could not be set up (its server did not start): exit 1 before the run."""


def _observed_lines(observed: dict) -> list[str]:
    lines = []
    lv = observed.get("live")
    if lv and "error" not in lv:
        lines.append(f"live ({lv['sink']}{' ' + lv['url'] if lv['url'] else ''}): {lv['rows_sent']} of "
                     f"{lv['rows_kept']} steps sent at {lv['rate_hz']:g} Hz, {lv['rows_dropped']} dropped"
                     + (f"; {lv['problem']}" if lv["problem"] else ""))
    rt = observed.get("realtime")
    if rt and "error" not in rt:
        ratio = f"{rt['wall_over_sim']:.4f}" if rt["wall_over_sim"] is not None else "—"
        lines.append(f"paced at {rt['factor']:g}× real time: {rt['sim_s']:.3f} s simulated in {rt['wall_s']:.3f} s "
                     f"(wall ÷ sim {ratio}); lateness p50 {rt['lateness_p50_ms']:.3f} ms, p99 "
                     f"{rt['lateness_p99_ms']:.3f} ms, max {rt['lateness_max_ms']:.3f} ms; "
                     f"{rt['missed_deadlines']} missed deadlines" + ("" if rt["kept_pace"] else
                                                                    " (the machine could not keep the pace)"))
    return lines


def cmd_run(args) -> int:
    return _execute(args, _load_scenario(Path(args.scenario), args.set, table_option(args)))


def cmd_campaign(args) -> int:
    scenario = _load_scenario(Path(args.scenario) if args.scenario else DEFAULT_CAMPAIGN, args.set, table_option(args))
    if scenario.kind != "campaign":
        raise BadInput(f"{args.scenario}: kind is {scenario.kind!r}; twin campaign runs kind 'campaign' "
                       f"(use twin run for the others)")
    return _execute(args, scenario)



def add_parsers(sub) -> None:
    """``twin run`` and ``twin campaign``."""
    for name, helptext in (("run", "run one scenario file"),
                           ("campaign", "identification -> fit -> validation at no load and rated load -> report")):
        r = sub.add_parser(name, help=helptext)
        if name == "run":
            r.add_argument("scenario", help="scenario TOML file (see scenarios/)")
        else:
            r.add_argument("scenario", nargs="?", default=None, help="campaign TOML (default scenarios/campaign.toml)")
        r.add_argument("--out", default="logs", help="output root; the run goes to OUT/<run-id>/ (default logs)")
        r.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="override a scenario value (validated like the file); repeatable")
        r.add_argument("--json", action="store_true", help="print one JSON object with the results")
        r.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
        r.add_argument("--no-log", action="store_true", help="do not write the MCAP log (for quick experiments)")
        r.add_argument("--table", metavar="FILE",
                       help="table description file (default: the scenario's table = \"FILE\", else tables/paper.toml)")
        r.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                       help="run the FMI 2.0 (default) or the FMI 3.0 FMUs (built on demand into the cache folder, "
                            "$XDG_CACHE_HOME/hltst-twin)")
        r.add_argument("--live", action="store_true",
                       help="stream the replay recording to Rerun while the run goes on: a new viewer when a display "
                            "exists, else a gRPC server on 127.0.0.1:9876 (its URL is printed)")
        r.add_argument("--connect", default=None, metavar="URL", type=rerun_url,
                       help="with --live: stream to a running viewer or server (rerun+http://HOST:PORT/proxy)")
        r.add_argument("--serve", nargs="?", const="", default=None, metavar="ADDR", type=serve_address,
                       help="with --live: serve the stream over gRPC on ADDR (PORT, HOST or HOST:PORT; default "
                            "127.0.0.1:9876) for viewers that connect later")
        r.add_argument("--serve-linger", type=float, default=1.0, metavar="S",
                       help="with --serve: keep serving S seconds after the run, for viewers still receiving (1)")
        r.add_argument("--live-rate", type=positive_hz, default=100.0, metavar="HZ",
                       help="per-step series of the live stream at HZ (default 100, as twin replay)")
        r.add_argument("--realtime", nargs="?", const=1.0, default=None, type=realtime_factor, metavar="FACTOR",
                       help="pace the steps to wall clock: 1.0 real time (the default FACTOR), 0.5 half speed; "
                            "lateness in status.json")
        r.add_argument("--sign-key", metavar="PRIVATE", help="sign the finished log with this Ed25519 private key "
                                                             "(twin keygen): <run-id>.sig.json")
        r.set_defaults(func=cmd_run if name == "run" else cmd_campaign)
