"""The `twin` command. Exit codes: 0 success, 2 bad input, 1 failure."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(Exception):
    """A user error: printed without a traceback, exit code 2."""


def _print_json(obj) -> None:
    from .log.safetext import json_default, texts

    print(json.dumps(texts(obj), indent=2, default=json_default))


def _table(args):
    """The table of ``--table FILE`` (exit 2 naming FILE:LINE: key on a bad file), or None when not given."""
    path = getattr(args, "table", None)
    if path is None:
        return None
    from .runner.inputs.scenario import ScenarioError
    from .runner.inputs.table_file import load_table

    try:
        return load_table(Path(path))
    except ScenarioError as exc:
        raise BadInput(str(exc)) from None


def _table_or_default(args):
    from .runner.inputs.table_file import default_table

    return _table(args) or default_table()


def cmd_analyze(args) -> int:
    from .runner.experiments.analyze import AnalysisSettings, run_analysis

    try:
        settings = AnalysisSettings(stroke_step_mm=args.stroke_step, bound_percent=args.bound,
                                    mc_tables=args.mc_tables, seed=args.seed)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    table = _table_or_default(args)
    out = Path(args.out)
    result = run_analysis(settings, out, table)
    if args.json:
        _print_json(result)
    else:
        for name in ("pitch", "roll"):
            r = result[name]
            lf = r["linear_fit"]
            print(f"{name}: theta_m = {r['theta_m_over_pi']:.5f} pi rad; linear model x[deg] = "
                  f"{lf['slope_deg_per_mm']:.5f} s {lf['intercept_deg']:+.4f} (R^2 {lf['r2']:.7f}); inverse s = "
                  f"{lf['inverse_slope_mm_per_deg']:.4f} x[deg] + {lf['inverse_intercept_mm']:.4f}")
            ie, ce = r["independent_error"], r["coupling_error"]
            print(f"  independent error E: extreme {ie['extreme_percent']:.3f} %, extreme deviation "
                  f"{ie['extreme_deviation_percent']:.3f} %; coupling error: extreme {ce['extreme_percent']:.3f} %, "
                  f"deviation {ce['extreme_deviation_percent']:.3f} % over Δr in {ce['delta_r_range_mm']} mm")
            print("  volatility: " + "; ".join(f"δ={v['delta_mm']:+.2f}: μ {v['mu_percent']:+.4f} % σ "
                                               f"{v['sigma_percent']:.4f}" for v in r["volatility"]))
            print(f"  tolerance for |E| <= {r['bound_percent']} %: ±{r['tolerance_mm']:.4f} mm")
        for c in result["monte_carlo"]["classes"]:
            print(f"Monte Carlo ±{c['tolerance_mm']} mm: yield {c['yield'] * 100:.1f} % of {c['n_tables']} tables "
                  f"within {c['spec_deg']} deg; worst roll p95 {c['max_abs_roll_error_deg']['p95']:.4f} deg")
        print(f"wrote {out}/analysis.json and heat maps")
    return EXIT_OK


def cmd_identify(args) -> int:
    from .runner.experiments.identification import human_text, run_identify

    table = _table(args)
    data, table = _load_identification(Path(args.data), table)
    L4 = table.pitch.L_mm if args.L4 is None else args.L4
    L5 = table.roll.L_mm if args.L5 is None else args.L5
    try:
        result = run_identify(data, L4, L5, args.extended, Path(args.out) if args.out else None,
                              mean_radius=args.mean_radius, load=args.load, table=table)
    except ValueError as exc:
        raise BadInput(f"{args.data}: {exc}") from None
    if args.json:
        _print_json(result)
    else:
        print(human_text(result))
        if args.out:
            print(f"wrote {args.out}/identification.json, compensated_model.txt and residual plots")
    return EXIT_OK


def _load_identification(path: Path, table=None):
    """(rows, table): a CSV's rows checked against ``table`` (default: the default table), or a run's log's rows
    with the log's own table (``table``, when given, must be the same)."""
    from .runner.inputs.data import DataError, load_identification_csv
    from .runner.inputs.table_file import default_table

    try:
        exists = path.exists()
    except OSError as exc:  # e.g. a file name too long
        raise BadInput(f"{str(path)[:200]}: cannot read: {exc.strerror or exc}") from None
    if not exists:
        raise BadInput(f"{path}: no such file")
    if path.suffix == ".mcap":
        from .runner.logtools.logdata import identification_from_mcap
        from .runner.inputs.table_file import same_table_or_error, table_of_log

        try:
            data = identification_from_mcap(path)   # says why when the file is not a readable twin log
            logged = table_of_log(path)
            if table is not None:
                same_table_or_error(table, logged, f"the run in {path}")
            return data, logged
        except ValueError as exc:
            raise BadInput(str(exc)) from None
    table = table or default_table()
    try:
        return load_identification_csv(path, table), table
    except DataError as exc:
        raise BadInput(str(exc)) from None
    except ValueError as exc:
        raise BadInput(f"{path}: {exc}") from None


def cmd_design(args) -> int:
    from .core.design import uniform_design
    from .core.geometry import ANGLE_LIMIT_RAD
    import numpy as np

    from .core.design import search_work
    from .runner.inputs.scenario import MAX_DESIGN_WORK

    work = search_work(args.runs, args.factors)
    if work > MAX_DESIGN_WORK:
        raise BadInput(f"U_{args.runs}({args.runs}^{args.factors}): the generator search would take {work:.3g} "
                       f"operations (candidates × runs² × factors), at most {MAX_DESIGN_WORK:g}; use fewer runs "
                       f"or factors")
    try:
        d = uniform_design(args.runs, args.factors)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    lim = float(np.degrees(ANGLE_LIMIT_RAD))
    points = d.scaled(-lim, lim)
    if args.json:
        _print_json({"runs": d.runs, "factors": d.factors, "generator": list(d.generator),
                     "levels": d.levels.tolist(), "points": points.tolist(), "cd2": d.cd2})
        return EXIT_OK
    print(f"U_{d.runs}({d.runs}^{d.factors}) good lattice points, generator {d.generator}, CD2 = {d.cd2:.6f}")
    head = "run | " + " ".join(f"u{j + 1:<3}" for j in range(d.factors)) + " | targets over ±5 deg"
    print(head)
    for i in range(d.runs):
        print(f"{i + 1:3d} | " + " ".join(f"{u:<4d}" for u in d.levels[i]) + " | " +
              " ".join(f"{p:+7.3f}" for p in points[i]))
    return EXIT_OK


def cmd_fmu_build(args) -> int:
    from .fmu.build import build_all
    from .fmu.system_fmu import SystemFmuError
    from .log.atomic import write_failure

    notes: list[str] = []
    out = args.out or ("build/fmu3" if args.fmi == 3 else "build/fmu")
    try:
        paths = build_all(Path(out), notes, _table(args), fmi=args.fmi, system=True)
    except OSError as exc:
        print(f"twin: error: {write_failure(exc, out)}", file=sys.stderr)
        return EXIT_FAIL
    except SystemFmuError as exc:   # the FMUs and the SSP are in place; HLTST.fmu is not
        for note in notes:
            print(f"twin: {note}", file=sys.stderr)
        written = ", ".join(str(p) for p in getattr(exc, "paths", {}).values())
        which = f" for {args.table}" if args.table else ""
        print(f"twin: error: HLTST.fmu{which} not built: {exc}. Written: {written}", file=sys.stderr)
        return EXIT_FAIL
    for note in notes:
        print(f"twin: {note}", file=sys.stderr)
    if args.json:
        _print_json({k: str(v) for k, v in paths.items()})
    else:
        for name, path in paths.items():
            print(f"{name}: {path}")
    return EXIT_OK


DEFAULT_CAMPAIGN = Path(__file__).resolve().parent / "scenarios" / "campaign.toml"


def _load_scenario(path, overrides, table=None):
    from .runner.experiments.campaign import preflight
    from .runner.inputs.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(path, overrides, table)
        preflight(scenario)
    except ScenarioError as exc:
        raise BadInput(str(exc)) from None
    except ValueError as exc:
        raise BadInput(f"{path}: {exc}") from None
    return scenario


def _sign_key(args):
    """The private key of ``--sign-key`` (checked before any work: exit 2 when unusable), or None."""
    if not getattr(args, "sign_key", None):
        return None
    if getattr(args, "no_log", False):
        raise BadInput("--sign-key signs the log; it cannot go with --no-log")
    from .log.signing import SigningError, load_private_key

    try:
        load_private_key(Path(args.sign_key))
    except SigningError as exc:
        raise BadInput(f"--sign-key {exc}") from None
    return Path(args.sign_key)


def _execute(args, scenario) -> int:
    from .runner.experiments.run import execute, headline

    key = _sign_key(args)
    try:
        observers = _live_observers(args, scenario.table)
    except LiveUnavailable as exc:
        print(f"twin: error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    try:
        result = execute(scenario, Path(args.out), progress=not args.json and sys.stderr.isatty() or args.progress,
                         log=not args.no_log, fmi=args.fmi, extra_observers=observers, sign_key=key)
    except OSError as exc:  # before the run folder exists (a read-only or full --out): nothing was written
        from .log.atomic import write_failure

        print(f"twin: error: {write_failure(exc)} (no run folder, so no status.json)", file=sys.stderr)
        return EXIT_FAIL
    finally:
        for obs in observers:   # a live stream's server ends with the run, whatever happened
            getattr(obs, "close", lambda: None)()
    if args.json:
        _print_json({"run_id": result.run_id, "run_dir": str(result.run_dir), "status": result.status,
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


def _realtime_factor(text: str) -> float:
    """``--realtime [FACTOR]``: a number within the pacer's bounds."""
    from .cosim.pacing import MAX_FACTOR, MIN_FACTOR

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not MIN_FACTOR <= value <= MAX_FACTOR:
        raise argparse.ArgumentTypeError(f"must be within [{MIN_FACTOR:g}, {MAX_FACTOR:g}], got {text}")
    return value


def _live_observers(args, table=None) -> list:
    """The master observers asked for on the command line: the wall-clock pacer (``--realtime``) and the live
    Rerun stream (``--live``)."""
    observers = []
    if getattr(args, "realtime", None) is not None:
        from .cosim.pacing import Pacer

        observers.append(Pacer(args.realtime, warn=lambda msg: print(f"twin: {msg}", file=sys.stderr, flush=True)))
    if getattr(args, "live", False) or getattr(args, "connect", None) or getattr(args, "serve", None) is not None:
        observers.append(_live_stream(args, table))
    return observers


def _serve_address(text: str) -> str:
    """``--serve [ADDR]``: PORT, HOST or HOST:PORT (checked here, used by the live stream)."""
    from .log.rerun.live import parse_serve_address

    if text:
        try:
            parse_serve_address(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix("--serve: ")) from None
    return text


def _rerun_url(text: str) -> str:
    if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a Rerun gRPC URL (rerun+http://HOST:PORT/proxy)")
    return text


def _positive_hz(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 < value <= 10000:
        raise argparse.ArgumentTypeError(f"must be within (0, 10000] Hz, got {text}")
    return value


def _live_stream(args, table=None):
    """The live Rerun stream of ``--live`` / ``--connect URL`` / ``--serve [ADDR]`` (bad address: exit 2; a
    server that cannot start: exit 1, before the run)."""
    from .runner.live.live import choose_sink, live_stream

    if args.connect and args.serve is not None:
        raise BadInput("--connect and --serve: give one (a running viewer's URL, or serve one)")
    if not 0 <= args.serve_linger <= 3600:
        raise BadInput(f"--serve-linger must be within [0, 3600] s, got {args.serve_linger}")
    try:
        sink = choose_sink(args.connect, None if args.serve in (None, "") else args.serve, args.serve is not None)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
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


class LiveUnavailable(Exception):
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
    return _execute(args, _load_scenario(Path(args.scenario), args.set, _table(args)))


def cmd_campaign(args) -> int:
    scenario = _load_scenario(Path(args.scenario) if args.scenario else DEFAULT_CAMPAIGN, args.set, _table(args))
    if scenario.kind != "campaign":
        raise BadInput(f"{args.scenario}: kind is {scenario.kind!r}; twin campaign runs kind 'campaign' "
                       f"(use twin run for the others)")
    return _execute(args, scenario)


def cmd_verify(args) -> int:
    from .log.recover import RecoverError, check_target
    from .log.verify import recover, verify

    path = Path(args.log)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    if args.recover:
        try:
            check_target(path, Path(args.recover))  # before any work: never overwrite, folder must exist
        except RecoverError as exc:
            raise BadInput(str(exc)) from None
    public_key = None
    if args.key:
        from .log.signing import SigningError, load_public_key

        try:
            public_key = load_public_key(Path(args.key))
        except SigningError as exc:
            raise BadInput(f"--key {exc}") from None
    checks = verify(path, public_key)
    ok = all(c.ok for c in checks)
    out = {"log": str(path), "ok": ok, "checks": [c.__dict__ for c in checks]}
    if args.recover:
        try:
            out["recovered"] = recover(path, Path(args.recover))
        except RecoverError as exc:
            raise BadInput(str(exc)) from None
    if args.json:
        _print_json(out)
    else:
        for c in checks:
            print(f"{'PASS' if c.ok else 'FAIL'} {c.name:<12s} {c.detail}")
        if args.recover:
            r = out["recovered"]
            print(f"recovered {r['messages']} messages from {r['chunks']} intact chunks and {r['attachments']} "
                  f"attachments into {r['out']} (manifest {Path(r['manifest']).name})")
            for d in r["damaged_regions"]:
                print(f"  damaged bytes {d['start']}–{d['end']}: {d['why']}")
            for topic, e in r["lost"].items():
                ranges = ", ".join(_ns_range(a, b) for a, b in e["time_ranges_ns"][:4])
                print(f"  lost {e['messages']} messages on {topic}" + (f" at {ranges}" if ranges else ""))
            if r["attachments_lost"]:
                print(f"  lost attachments: {', '.join(r['attachments_lost'])}")
            if not r["lost"]:
                print("  no messages lost" + (" before the truncation" if r["truncated"] else ""))
            if r["truncated"]:
                t = r["last_time_ns"]
                print("  the file is truncated: what it held after " +
                      ("its start" if t is None else f"t = {t / 1e9:.3f} s") + " is unknown")
        rec = next((c for c in checks if c.name == "recovered"), None)
        note = f"; {rec.detail.split(';')[0]}" if rec is not None and ok else ""
        print(f"verdict: {'OK' if ok else 'FAILED'} ({path}{note})")
    return EXIT_OK if ok else EXIT_FAIL


def _ns_range(a, b) -> str:
    def s(t, edge):
        return edge if t is None else f"{t / 1e9:.3f}"

    return f"{s(a, 'start')}–{s(b, 'end of file')} s"


def cmd_replay(args) -> int:
    from .log.fastreader import readable
    from .runner.logtools.replay_scene import replay

    path = Path(args.log)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    problem = readable(path)
    if problem:
        raise BadInput(f"{path}: cannot read the log ({problem}); twin verify says why, --recover repairs it")
    if args.every is not None and args.rate is not None:
        raise BadInput("give --every or --rate, not both")
    if args.every is not None and not 1 <= args.every <= 10**9:
        raise BadInput(f"--every must be an integer in [1, 1e9], got {args.every}")
    if args.rate is not None and not (0 < args.rate <= 1e9):
        raise BadInput(f"--rate must be a number of Hz in (0, 1e9], got {args.rate}")
    if args.save:
        folder = Path(args.save).resolve().parent
        if not folder.is_dir():
            raise BadInput(f"--save {args.save}: no folder {folder}")
        if not os.access(folder, os.W_OK):
            raise BadInput(f"--save {args.save}: cannot write in {folder}")
    from .log.fastreader import DamagedLog
    from .log.reader import ForeignEncoding

    try:
        result = replay(path, Path(args.save) if args.save else None, every=args.every, rate_hz=args.rate)
    except (DamagedLog, ForeignEncoding) as exc:  # a damaged chunk or a channel twin cannot decode: nothing kept
        raise BadInput(str(exc) if str(exc).startswith(str(path)) else f"{path}: {exc}") from None
    except RuntimeError as exc:  # the Rerun SDK reports file errors as RuntimeError
        print(f"twin: error: the recording could not be written: {exc}", file=sys.stderr)
        return EXIT_FAIL
    if args.json:
        _print_json(result)
    else:
        print(f"wrote {result['rrd']}" + (" and opened the viewer" if result["viewer"] else ""))
    return EXIT_OK


def cmd_audit(args) -> int:
    from .runner.logtools.audit import audit, human_text

    path = Path(args.log)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    result = audit(path, resimulate=not args.no_resimulate)
    if args.json:
        _print_json(result)
    else:
        print(human_text(result))
    return EXIT_OK if result["ok"] else EXIT_FAIL


DEFAULT_SWEEP = Path(__file__).resolve().parent / "scenarios" / "sweep_tolerance.toml"


def cmd_sweep(args) -> int:
    from .runner.inputs.scenario import ScenarioError
    from .runner.sweep.sweep import load_sweep, run_sweep, summary_lines

    if args.workers is not None and args.scheduler:
        raise BadInput("give --workers or --scheduler, not both")
    if args.samples is not None and args.samples < 1:
        raise BadInput("--samples must be >= 1")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise BadInput("--workers must be 1 … 256 (local worker processes)")
    try:
        sweep = load_sweep(Path(args.sweep) if args.sweep else DEFAULT_SWEEP, args.samples, args.table)
    except ScenarioError as exc:
        raise BadInput(str(exc)) from None
    summary = run_sweep(sweep, Path(args.out), args.workers, args.scheduler,
                        progress=not args.json and sys.stderr.isatty(), sign_key=_sign_key(args))
    if args.json:
        _print_json(summary)
    else:
        print("\n".join(summary_lines(summary)))
    return EXIT_OK if summary["failed"] == 0 else EXIT_FAIL


def cmd_keygen(args) -> int:
    from .log.signing import SigningError, keygen

    try:
        private, public = keygen(Path(args.folder))
    except SigningError as exc:
        raise BadInput(str(exc)) from None
    if args.json:
        _print_json({"private_key": str(private), "public_key": str(public)})
    else:
        print(f"private key: {private} (mode 0600; keep it secret, sign with --sign-key {private})")
        print(f"public key:  {public} (give it to whoever verifies: twin verify LOG --key {public})")
    return EXIT_OK


def cmd_bench(args) -> int:
    root = Path(__file__).resolve().parents[1]
    if not (root / "bench" / "benchmarks.py").exists():
        raise BadInput(f"no bench/ folder next to the package ({root}); run from a source checkout")
    sys.path.insert(0, str(root))
    from bench.benchmarks import run_all, table

    results = run_all(quick=args.quick)
    if args.json:
        _print_json(results)
    else:
        print(table(results))
    return EXIT_OK


def _bounded(option: str, kind=float):
    """argparse type: a number within ``LIMITS[option]`` (finite; bounds in README "Limits"), else exit 2 naming
    the option."""
    from .runner.inputs.scenario import LIMITS

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            shown = repr(text) if len(text) <= 40 else repr(text[:37]) + "..."
            raise argparse.ArgumentTypeError(f"{shown} is not {'an integer' if kind is int else 'a number'}") from None
        if (msg := LIMITS[option].problem(value)):
            raise argparse.ArgumentTypeError(msg)
        return value

    return parse


# -- issue 16: the twin beside a real table (twin commands, twin validate, twin shadow) -------------------------
def _table_model(args):
    from .runner.field.identified import IdentifiedError, TableModel

    if args.identified and (args.delta_r4 is not None or args.delta_r5 is not None):
        raise BadInput("give --identified or --delta-r4/--delta-r5, not both")
    table = _table_or_default(args)
    if args.identified:
        try:
            return TableModel.from_identification(Path(args.identified), table)
        except IdentifiedError as exc:
            raise BadInput(str(exc)) from None
    import math

    values = {}
    for key in ("delta_r4", "delta_r5"):
        v = getattr(args, key)
        if v is not None and not (math.isfinite(v) and abs(v) <= 5.0):
            raise BadInput(f"--{key.replace('_', '-')}: {v!r} must be a finite side difference within ±5 mm")
        values[f"{key}_mm"] = float(v or 0.0)
    return TableModel.given(table, **values)


def cmd_commands(args) -> int:
    import math

    import numpy as np

    from .runner.field.commands import COLUMNS, command_rows, csv_cells, load_targets_csv
    from .runner.inputs.data import DataError

    given = [args.targets is not None, args.design is not None, args.pitch is not None or args.roll is not None]
    if sum(given) != 1:
        raise BadInput("give exactly one of --targets FILE, --design N, or --pitch DEG --roll DEG")
    if args.csv and args.json:
        raise BadInput("give --csv OUT or --json, not both")
    if not (math.isfinite(args.payload) and 0.0 <= args.payload <= 1e5):
        raise BadInput(f"--payload: {args.payload!r} must be a finite mass in [0, 100000] kg")
    model = _table_model(args)
    if args.targets is not None:
        try:
            targets = load_targets_csv(Path(args.targets))
        except DataError as exc:
            raise BadInput(str(exc)) from None
    elif args.design is not None:
        from .runner.experiments.campaign import design_targets_deg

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
        _print_json({"mode": args.mode, "payload_kg": args.payload, "model": model.as_dict(), "targets": rows,
                     "refused": refused})
    elif args.csv:
        from .runner.outputs.outfiles import atomic_write_csv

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
    from .runner.inputs.data import DataError
    from .runner.field.validate import human_text, load_measured_csv, run_validate

    from .runner.inputs.scenario import LIMITS

    if (msg := LIMITS["validate --bootstrap"].problem(args.bootstrap)):
        raise BadInput(f"--bootstrap: {msg}")
    try:
        rows = load_measured_csv(Path(args.measured))
    except DataError as exc:
        raise BadInput(str(exc)) from None
    result = run_validate(rows, args.baseline, args.bootstrap, args.seed, Path(args.out) if args.out else None)
    if args.json:
        _print_json(result)
    else:
        print("\n".join(human_text(result)))
        if args.out:
            print(f"wrote {args.out}/validation.json and {len(result['figures'])} figures")
    return EXIT_OK


def cmd_shadow(args) -> int:
    if getattr(args, "opcua", None):      # live from a controller's OPC UA server
        from .cli_opcua import cmd_shadow_opcua

        return cmd_shadow_opcua(args)
    from .runner.inputs.data import DataError
    from .runner.field.shadow import ShadowSettings, human_text, read_record, record_from_log, run_shadow, write_record

    if args.export_record:
        if args.record or args.identified:
            raise BadInput("--export-record LOG.mcap OUT takes no RECORD or --identified")
        log, out = (Path(p) for p in args.export_record)
        if out.resolve() == log.resolve():
            raise BadInput("--export-record: OUT must be a new file, not the log itself")
        if args.rate is not None and not args.rate >= 10.0:
            raise BadInput(f"--rate: {args.rate!r} Hz; a record needs >= 10 Hz")
        try:
            rec = record_from_log(log, args.rate)
        except DataError as exc:
            raise BadInput(str(exc)) from None
        write_record(out, rec)
        print(f"wrote {rec.n} samples at {1.0 / rec.step_s:.4g} Hz to {out}")
        return EXIT_OK
    if not args.record:
        raise BadInput("give a RECORD.(csv|mcap), or --export-record LOG.mcap OUT.csv")
    settings = ShadowSettings(args.drift_mm, args.window, args.settle_tol_mm, args.dwell_s, args.block_s)
    try:
        settings.check()
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    args.delta_r4 = args.delta_r5 = None
    model = _table_model(args)
    live = factory = _shadow_live(args) if args.live or args.connect or args.serve is not None else None
    try:
        try:
            if args.follow:
                rec = _follow(args, model, settings, live)
                live = None       # the live view went along with the follow
            else:
                rec = read_record(Path(args.record), model.table)
        except DataError as exc:
            raise BadInput(str(exc)) from None
        from .runner.session.twin_system import ensure_fmus

        out = None if args.no_log else Path(args.out or Path("logs") / "shadow" / Path(args.record).stem)
        result = run_shadow(rec, model, settings, out, ensure_fmus()["SwingTable"],
                            reference_given=bool(args.identified), live=live)
    finally:
        if factory is not None:     # a served stream's server ends with the command, whatever happened
            factory.stop()
    if args.json:
        _print_json(result)
    else:
        print("\n".join(human_text(result)))
        if out is not None:
            print(f"wrote {', '.join(result['files'])} to {out}")
    return EXIT_OK


def _shadow_live(args):
    """``twin shadow --live``: the shadow recording streamed while the twin runs beside the record."""
    from .runner.live.live import choose_sink, shadow_live_stream

    if args.connect and args.serve is not None:
        raise BadInput("--connect and --serve: give one (a running viewer's URL, or serve one)")
    sink = choose_sink(args.connect, args.serve or None, args.serve is not None)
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
    from .runner.field.follow import follow_record

    if not 0 < args.idle_s <= 86400 or not 0.001 <= args.poll_s <= 60:
        raise BadInput(f"--idle-s must be within (0, 86400] s and --poll-s within [0.001, 60] s, got "
                       f"{args.idle_s}, {args.poll_s}")
    path = Path(args.record)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    out = sys.stderr if args.json else sys.stdout
    fmu = None
    if live is not None:
        from .runner.session.twin_system import ensure_fmus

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


def _add_twin_beside_table_parsers(sub) -> None:
    from .core.control import CONTROLLERS

    c = sub.add_parser("commands", help="cylinder set points for a real table's controller, per target pose")
    c.add_argument("--targets", metavar="FILE", help="CSV with columns pitch_deg,roll_deg")
    c.add_argument("--design", type=_bounded("design --runs", int), metavar="N",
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
    s.add_argument("--connect", default=None, metavar="URL", type=_rerun_url, help="with --live: a running viewer")
    s.add_argument("--serve", nargs="?", const="", default=None, metavar="ADDR", type=_serve_address,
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
# -- end of issue 16 block -------------------------------------------------------------------------------------

#: the helpers twin.cli_opcua (the OPC UA commands) shares with the commands here
table_model, table_or_default, print_json = _table_model, _table_or_default, _print_json


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .core.geometry import PITCH, ROLL

    p = argparse.ArgumentParser(prog="twin", description="hltst-twin: digital twin of a heavy-load swing table")
    p.add_argument("--version", action="version", version=f"twin {__version__}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    a = sub.add_parser("analyze", help="numerical analysis: heat maps, volatility, tolerance, Monte Carlo")
    a.add_argument("--out", default="logs/analysis", help="output folder (default logs/analysis)")
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.add_argument("--stroke-step", type=_bounded("analyze --stroke-step"), default=1.0, help="stroke grid step [mm] (default 1)")
    a.add_argument("--bound", type=_bounded("analyze --bound"), default=0.26, help="|E| bound for the tolerance design [%%]")
    a.add_argument("--mc-tables", type=_bounded("analyze --mc-tables", int), default=2000, help="Monte Carlo tables per tolerance class")
    a.add_argument("--seed", type=_bounded("analyze --seed", int), default=0)
    a.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    a.set_defaults(func=cmd_analyze)

    i = sub.add_parser("identify", help="fit Δr4, Δr5 from identification data (CSV or a run's MCAP log)")
    i.add_argument("data")
    i.add_argument("--json", action="store_true")
    i.add_argument("--extended", action="store_true", help="also fit the zero-offset model and compare by AIC")
    i.add_argument("--mean-radius", action="store_true",
                   help="also fit the mean contour error of each layer (M7 assumes δ1 = 0)")
    i.add_argument("--load", action="store_true",
                   help="also fit the support compliance (needs a payload_kg column with two or more payloads)")
    i.add_argument("--out", default=None, help="write identification.json, the model and residual plots here")
    i.add_argument("--L4", type=_bounded("identify --L4"), default=None,
                   help=f"pitch groove spacing [mm] (default the table's L_mm, {PITCH.L_mm:g} for the paper's)")
    i.add_argument("--L5", type=_bounded("identify --L5"), default=None,
                   help=f"roll groove spacing [mm] (default the table's L_mm, {ROLL.L_mm:g} for the paper's)")
    i.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml; for a "
                                                   "run's .mcap the log's own table)")
    i.set_defaults(func=cmd_identify)

    d = sub.add_parser("design", help="uniform design U_N(N^K) by good lattice points")
    d.add_argument("--runs", type=_bounded("design --runs", int), default=13)
    d.add_argument("--factors", type=_bounded("design --factors", int), default=2)
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_design)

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
        r.add_argument("--connect", default=None, metavar="URL", type=_rerun_url,
                       help="with --live: stream to a running viewer or server (rerun+http://HOST:PORT/proxy)")
        r.add_argument("--serve", nargs="?", const="", default=None, metavar="ADDR", type=_serve_address,
                       help="with --live: serve the stream over gRPC on ADDR (PORT, HOST or HOST:PORT; default "
                            "127.0.0.1:9876) for viewers that connect later")
        r.add_argument("--serve-linger", type=float, default=1.0, metavar="S",
                       help="with --serve: keep serving S seconds after the run, for viewers still receiving (1)")
        r.add_argument("--live-rate", type=_positive_hz, default=100.0, metavar="HZ",
                       help="per-step series of the live stream at HZ (default 100, as twin replay)")
        r.add_argument("--realtime", nargs="?", const=1.0, default=None, type=_realtime_factor, metavar="FACTOR",
                       help="pace the steps to wall clock: 1.0 real time (the default FACTOR), 0.5 half speed; "
                            "lateness in status.json")
        r.add_argument("--sign-key", metavar="PRIVATE", help="sign the finished log with this Ed25519 private key "
                                                             "(twin keygen): <run-id>.sig.json")
        r.set_defaults(func=cmd_run if name == "run" else cmd_campaign)

    v = sub.add_parser("verify", help="audit an MCAP log: CRCs, summary, counts, sequence, hashes, manifest")
    v.add_argument("log")
    v.add_argument("--recover", metavar="OUT.mcap", help="write every readable message into a new file")
    v.add_argument("--key", metavar="PUBLIC", help="also require a valid Ed25519 signature by this public key "
                                                   "(twin keygen; the log's <stem>.sig.json)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_verify)

    au = sub.add_parser("audit", help="rebuild a run's fit and tables from the log's raw signals and compare "
                                      "with its attached report (exit 1 on a mismatch)")
    au.add_argument("log")
    au.add_argument("--json", action="store_true")
    again = au.add_mutually_exclusive_group()
    again.add_argument("--resimulate", action="store_true",
                       help="re-execute the attached FMUs with the logged parameters and inputs and compare every "
                            "/fmu/* value bit for bit (the default)")
    again.add_argument("--no-resimulate", action="store_true", help="skip the re-execution")
    au.set_defaults(func=cmd_audit)

    rp = sub.add_parser("replay", help="MCAP log -> Rerun recording (viewer when a display exists)")
    rp.add_argument("log")
    rp.add_argument("--save", metavar="OUT.rrd", help="write the recording here instead of opening the viewer")
    rp.add_argument("--every", type=int, default=None, metavar="N",
                    help="replay every N-th step of the per-step series (1 = every step)")
    rp.add_argument("--rate", type=float, default=None, metavar="HZ",
                    help="replay the per-step series at HZ (first step of each 1/HZ; default 100)")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=cmd_replay)

    sw = sub.add_parser("sweep", help="many manufactured tables, one campaign each, on Dask distributed")
    sw.add_argument("sweep", nargs="?", default=None, help="sweep TOML (default scenarios/sweep_tolerance.toml)")
    sw.add_argument("--samples", type=_bounded("sweep --samples", int), default=None, help="tables per tolerance class")
    sw.add_argument("--workers", type=_bounded("sweep --workers", int), default=None, help="local worker processes (default: one per core)")
    sw.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (tcp://host:8786)")
    sw.add_argument("--out", default="logs", help="output root (default logs)")
    sw.add_argument("--json", action="store_true")
    sw.add_argument("--table", metavar="FILE", help="run every campaign on this table (default: the base scenario's)")
    sw.add_argument("--sign-key", metavar="PRIVATE", help="sign every table's log with this Ed25519 private key "
                                                          "(the path must be readable by the workers)")
    sw.set_defaults(func=cmd_sweep)

    kg = sub.add_parser("keygen", help="write an Ed25519 key pair for signing logs (private key mode 0600)")
    kg.add_argument("folder", metavar="DIR", help="folder for twin-signing.key and twin-signing.pub (created if "
                                                  "missing; existing keys are never overwritten)")
    kg.add_argument("--json", action="store_true")
    kg.set_defaults(func=cmd_keygen)

    b = sub.add_parser("bench", help="side-by-side benchmarks (docs/speed.md); prints ratios measured in this run")
    b.add_argument("--quick", action="store_true", help="smaller sizes (about a minute)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)

    f = sub.add_parser("fmu", help="FMU tools")
    fsub = f.add_subparsers(dest="fmu_command", required=True)
    fb = fsub.add_parser("build", help="build SwingTable.fmu, Compensator.fmu, HydraulicCylinder.fmu, HLTST.ssp and "
                                       "HLTST.fmu (the whole table as one FMU, docs/fmus.md)")
    fb.add_argument("--out", default=None, help="output folder (default build/fmu; with --fmi 3: build/fmu3)")
    fb.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                    help="FMI version of the FMUs: 2 (pythonfmu, default) or 3 (pythonfmu3)")
    fb.add_argument("--json", action="store_true")
    fb.add_argument("--table", metavar="FILE",
                    help="HLTST.ssp's parameter set and HLTST.fmu's start values for this table (default "
                         "tables/paper.toml)")
    fb.set_defaults(func=cmd_fmu_build)
    _add_twin_beside_table_parsers(sub)   # issue 16
    from .cli_opcua import add_parsers    # twin shadow --opcua, twin serve, twin rehearse

    add_parsers(sub, sys.modules[__name__])
    return p


class _NamedStdout:
    """``sys.stdout`` whose write errors name it ("no space left on device while writing standard output")."""

    NAME = "standard output"

    def __init__(self, stream):
        self._stream = stream

    def _named(self, call, *args):
        try:
            return call(*args)
        except OSError as exc:
            if exc.filename is None:
                exc.filename = self.NAME
            raise

    def write(self, text):
        return self._named(self._stream.write, text)

    def flush(self):
        return self._named(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _silence_stdout() -> None:
    """Standard output failed: point it at /dev/null, so that the flush at exit does not fail again."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):   # not a file (a redirection inside Python)
        pass


def main(argv=None) -> int:
    from .log.safetext import install_stream_errors

    from .runner.session.cache import CacheError

    install_stream_errors(sys.stdout, sys.stderr)   # a non-UTF-8 locale: escapes, never UnicodeEncodeError
    stdout = sys.stdout
    try:
        parser = build_parser()   # imports numpy (the table's defaults): a missing dependency is caught below
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # argparse exits 2 on bad usage
            return int(exc.code or 0)
        sys.stdout = _NamedStdout(stdout)
        code = args.func(args)
        sys.stdout.flush()   # what is still buffered fails here (a full disk behind `> FILE`), not at exit
        return code
    except BadInput as exc:
        print(f"twin: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("twin: interrupted", file=sys.stderr)
        return EXIT_FAIL
    except CacheError as exc:   # the user's cache folder (the FMUs built on demand) is full or not writable
        print(f"twin: error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    except BrokenPipeError:  # `twin … | head`: the reader left, nothing went wrong here
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except OSError as exc:  # a full disk, a read-only output folder, …: one sentence naming the file
        import errno

        from .log.atomic import write_failure

        if exc.filename == _NamedStdout.NAME:
            _silence_stdout()
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.ETIMEDOUT):   # writes only
            print(f"twin: error: {write_failure(exc)}", file=sys.stderr)
        else:
            print(f"twin: error: {exc.filename or ''}{': ' if exc.filename else ''}{exc.strerror or exc}",
                  file=sys.stderr)
        return EXIT_FAIL
    except ImportError as exc:  # a dependency missing from this Python (or the FMU build's) is not a defect
        from .runner.session.dependencies import dependency_problem

        if os.environ.get("TWIN_DEBUG"):
            raise
        problem = dependency_problem(exc)
        if problem is None:   # one of twin's own modules: a defect
            return _internal_error(exc)
        print(f"twin: error: {problem}", file=sys.stderr)
        return EXIT_FAIL
    except Exception as exc:  # a defect of ours: one sentence, the traceback only when asked for
        if os.environ.get("TWIN_DEBUG"):
            raise
        return _internal_error(exc)
    finally:
        sys.stdout = stdout


def _internal_error(exc: Exception) -> int:
    print(f"twin: internal error: {type(exc).__name__}: {exc} (a defect of twin; TWIN_DEBUG=1 shows the "
          f"traceback)", file=sys.stderr)
    return EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
