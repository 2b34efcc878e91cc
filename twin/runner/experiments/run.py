"""Running a scenario end to end: run folder, FMUs, sessions, results, report, log.

A run folder is ``OUT/<run-id>`` with run id ``<name>-<10 hex of the scenario's hash>``, so the same
scenario and seed get the same id (and, with the log, the same bytes). An existing folder is never
overwritten: the run takes the next free ``-rN`` suffix.
"""
from __future__ import annotations

import hashlib
import json
import math
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path

from ...core.control import Controller
from ...core.geometry import PlantParams
from ...core.identify import fit
from ...cosim.master import FMIError
from ...log.atomic import write_atomic, write_failure
from .campaign import (RunContext, identification_rows_data, progress_total, run_campaign, run_identification,
                       run_trajectory, run_uniform)
from ..outputs.outfiles import write_identification_csv
from ..session.dependencies import dependency_problem
from ..outputs.claims import audit_scope
from ..inputs.faults import Fault
from ..outputs.metrics import fit_summary, reductions, validation_metrics
from ..outputs.report import campaign_report, design_table, write_rows_csv
from ..inputs.scenario import Scenario
from ..session.twin_system import FaultDetected, ensure_fmus


@dataclass
class RunResult:
    run_id: str
    run_dir: Path
    status: str                  # "ok", "interrupted", "failed"
    summary: dict = field(default_factory=dict)
    error: str | None = None
    files: list = field(default_factory=list)
    observed: dict = field(default_factory=dict)   # observers' reports (``status_key`` → ``status()``)


def run_id_for(scenario: Scenario) -> str:
    blob = json.dumps(scenario.as_dict(), sort_keys=True, default=str).encode()
    return f"{scenario.name}-{hashlib.sha256(blob).hexdigest()[:10]}"


def new_run_dir(out_root: Path, run_id: str) -> tuple[str, Path]:
    """Create a fresh run folder under ``out_root`` (never reusing an existing one)."""
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    rid, k = run_id, 1
    while True:
        d = out_root / rid
        try:
            d.mkdir()
            return rid, d
        except FileExistsError:
            k += 1
            rid = f"{run_id}-r{k}"


def plant_truth(plant: PlantParams) -> dict:
    """The plant's contour errors and side differences (a report's ``truth``) [mm]."""
    return {"delta_r4_mm": plant.delta_r4_mm, "delta_r5_mm": plant.delta_r5_mm,
            "delta_pitch_side1_mm": plant.delta_pitch_side1_mm, "delta_pitch_side2_mm": plant.delta_pitch_side2_mm,
            "delta_roll_side1_mm": plant.delta_roll_side1_mm, "delta_roll_side2_mm": plant.delta_roll_side2_mm}


#: Signals that stop a run like Ctrl-C: between steps during the simulation, at once during the analysis.
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def execute(scenario: Scenario, out_root: Path, progress: bool = True, build_dir: Path | None = None,
            log: bool = True, analysis: bool = True, extra_observers=(), fmi: int = 2, sign_key=None) -> RunResult:
    """Run ``scenario``; results and the MCAP log (``<run-id>.mcap`` + manifest) go to a new run folder.

    SIGINT (Ctrl-C), SIGTERM and SIGHUP stop between steps (during a campaign's analysis phase: at once); a
    stop, a fault, a refusal or a write error (full disk, read-only folder) ends the run with the log finished
    (``run_end``), the results so far (CSV rows done, ``report.json`` marked partial) and ``status.json``.
    Every result file is written atomically. ``fmi``: run the FMI 2.0 (default) or the FMI 3.0 FMUs.
    ``sign_key`` (an Ed25519 private key or its file): the finished log is signed (``twin.log.signing``:
    ``<run-id>.sig.json``), whatever the run's status."""
    if analysis and scenario.kind == "campaign":
        # a campaign that will analyse loads its figures' module (matplotlib's Agg renderer) now, before any stop
        # can land inside that first import during the analysis (it then failed with "type RendererAgg is already
        # registered"); the other kinds have no analysis and draw no figure: they do not pay its ~0.5 s
        from ..outputs import figures  # noqa: F401
    paths = ensure_fmus(build_dir, fmi) if build_dir else ensure_fmus(fmi=fmi)
    run_id, run_dir = new_run_dir(out_root, run_id_for(scenario))
    result = RunResult(run_id, run_dir, "ok")
    ctx = RunContext(paths["HLTST"], [], None,
                     faults=sorted((Fault(**f) for f in scenario.faults), key=lambda f: f.time_s))
    got = []                                  # names of the stop signals received

    def on_signal(signum, frame):
        got.append(signal.Signals(signum).name)
        ctx.stop.requested = True
        if ctx.phase == "analysis":
            ctx.phase = "stopping"
            raise KeyboardInterrupt

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            previous[sig] = signal.signal(sig, on_signal)
    observers = list(extra_observers)
    bar = None

    def end_simulation():
        """After the last step: every message durable on disk before the (long) analysis."""
        for obs in observers:
            getattr(obs, "end_simulation", lambda: None)()

    try:
        write_atomic(run_dir / "scenario.json", json.dumps(scenario.as_dict(), indent=2))
        # status "running" now: a killed run says so, and the final status can reuse its space on a full disk
        write_atomic(run_dir / "status.json", json.dumps({"run_id": run_id, "status": "running"}).ljust(1024))
        if log:
            from ..outputs.logsetup import make_logger

            observers.insert(0, make_logger(run_id, run_dir, paths, scenario))
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=progress_total(scenario), desc=f"{scenario.kind} {run_id}", unit="move", leave=False)
        ctx.observers, ctx.progress = observers, (bar.update if bar else None)
        result.summary = _dispatch(scenario, ctx, run_dir, analysis, end_simulation)
        ctx.stop.check()  # a stop that came after the last step: the run did not end on its own
    except KeyboardInterrupt:
        how = got[0] if got else "SIGINT"
        how = "the user (Ctrl-C)" if how == "SIGINT" else how
        result.status, result.error = "interrupted", f"interrupted by {how}; results so far are kept"
    except FaultDetected as exc:
        result.status, result.error = "fault", str(exc)
    except ValueError as exc:  # a check that could only run mid-run, e.g. identified Δr make a target unreachable
        result.status, result.error = "failed", f"refused: {exc}"
    except FMIError as exc:
        result.status, result.error = "failed", str(exc)
    except OSError as exc:  # full disk, read-only folder, …: say which file
        result.status, result.error = "failed", write_failure(exc)
    except Exception as exc:  # a defect of ours: the log is still finished and status.json tells the truth
        problem = dependency_problem(exc, needed_by="the run")   # unless a dependency this Python lacks
        result.status, result.error = "failed", problem or f"internal error: {type(exc).__name__}: {exc}"
    finally:
        ctx.phase = "stopping"              # from here on a signal is only recorded
        if bar is not None:
            bar.close()
        problems = []
        if result.status != "ok":
            try:
                _write_partial(run_dir, scenario, ctx, result)
            except OSError as exc:
                problems.append(f"the results so far could not be written ({write_failure(exc)})")
        report = run_dir / "report.json"
        for obs in observers:
            close = getattr(obs, "close", None)
            if close is not None:
                try:
                    if report.is_file() and hasattr(obs, "attach_report"):  # the log ends with the report
                        obs.attach_report(report.read_bytes())
                    close(result.status)
                except OSError as exc:
                    why = write_failure(exc)
                    problems.append("the log could not be finished" + ("" if why == result.error else f" ({why})")
                                    + "; twin verify --recover reads what it holds")
        log_path = run_dir / f"{run_id}.mcap"
        if sign_key is not None and log and log_path.is_file():
            from ...log.signing import SigningError, sign_log

            try:
                sign_log(log_path, sign_key)
            except (OSError, SigningError) as exc:
                problems.append(f"the log could not be signed ({write_failure(exc) if isinstance(exc, OSError) else exc})")
        if problems:
            result.error = "; ".join([result.error or "failed"] + problems)
            result.status = "failed" if result.status == "ok" else result.status
        status = {"run_id": run_id, "status": result.status, "error": result.error, "sim_time_s": ctx.time_s,
                  "signals": got}
        for obs in observers:   # e.g. the pacer's lateness, the live stream's drops
            key = getattr(obs, "status_key", None)
            if key:
                try:
                    result.observed[key] = obs.status()
                except Exception as exc:   # a report must not turn a finished run into a failed one
                    result.observed[key] = {"error": f"{type(exc).__name__}: {exc}"}
        status.update(result.observed)
        try:
            _write_status(run_dir / "status.json", json.dumps(status, indent=2))
        except OSError as exc:
            result.error = f"{result.error or result.status}; status.json could not be written ({write_failure(exc)})"
            result.status = "failed" if result.status == "ok" else result.status
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    try:
        result.files = sorted(p.name for p in run_dir.iterdir())
    except OSError:
        result.files = []
    return result


def _write_status(path: Path, text: str) -> None:
    """Atomically; on a full disk, in place over the "running" status written at the start (its space)."""
    import errno

    try:
        write_atomic(path, text)
    except OSError as exc:
        if exc.errno != errno.ENOSPC or not path.exists():
            raise
        with open(path, "r+b") as fh:
            fh.write(text.encode())
            fh.truncate()


def _write_partial(run_dir: Path, scenario: Scenario, ctx: RunContext, result: RunResult) -> None:
    """The rows done so far (files not yet written in full) and a ``report.json`` marked partial."""
    written = []
    for stem, rows in ctx.partial.items():
        path = run_dir / f"{stem}.csv"
        if not rows or path.exists():
            continue
        if stem.startswith("identification"):
            write_identification_csv(path, identification_rows_data(rows))
        else:
            write_rows_csv(path, rows)
        written.append(path.name)
    if not (run_dir / "report.json").exists():
        report = {"kind": scenario.kind, "partial": True, "status": result.status, "error": result.error,
                  "sim_time_s": ctx.time_s, "rows_done": {k: len(v) for k, v in ctx.partial.items()},
                  "files_written_partial": written}
        if scenario.kind == "trajectory":
            report["points"] = ctx.partial.get("trajectory", [])
        report["audit_scope"] = audit_scope(report, partial=True)
        write_atomic(run_dir / "report.json", json.dumps(report, indent=2, default=str))


def _dispatch(scenario: Scenario, ctx: RunContext, run_dir: Path, analysis: bool,
              end_simulation=lambda: None) -> dict:
    kind = scenario.kind
    plant = scenario.plant_params()
    c = scenario.controller
    if kind == "identification":
        ctrl = Controller.from_section(c["mode"], c)
        data, _ = run_identification(scenario, ctx, ctrl)
        write_identification_csv(run_dir / "identification.csv", data)
        geoms = {"pitch": scenario.table.pitch, "roll": scenario.table.roll}
        res = fit(data, plant.L4_mm, plant.L5_mm, model="radius", **geoms)
        paper = fit(data, plant.L4_mm, plant.L5_mm, model="plain", **geoms)
        summary = {"kind": kind, "identified": fit_summary(res), "identified_paper_model": fit_summary(paper),
                   "truth": plant_truth(plant)}
        summary["audit_scope"] = audit_scope(summary)
        write_atomic(run_dir / "report.json", json.dumps(summary, indent=2))
        return summary
    if kind == "uniform_design":
        controllers = {name: Controller.from_section(name, c) for name in scenario.experiment["controllers"]}
        rows, design = run_uniform(scenario, ctx, controllers, scenario.experiment["payloads_kg"],
                                   scenario.experiment["runs"])
        write_rows_csv(run_dir / "validation.csv", rows)
        metrics = validation_metrics(rows)
        summary = {"kind": kind, "validation": metrics, "reductions": reductions(metrics),
                   "design": design_table(design), "scenario": scenario.as_dict()}
        summary["audit_scope"] = audit_scope(summary)
        write_atomic(run_dir / "report.json", json.dumps(summary, indent=2))
        return summary
    if kind == "trajectory":
        rows = run_trajectory(scenario, ctx)
        write_rows_csv(run_dir / "trajectory.csv", rows)
        summary = {"kind": kind, "points": rows}
        summary["audit_scope"] = audit_scope(summary)
        write_atomic(run_dir / "report.json", json.dumps(summary, indent=2))
        return summary
    # campaign
    result = run_campaign(scenario, ctx)
    end_simulation()
    write_identification_csv(run_dir / "identification.csv", result["identification_data"])
    if result.get("identification_data_loaded") is not None:
        write_identification_csv(run_dir / "identification_rated_load.csv", result["identification_data_loaded"])
    an = None
    if analysis:
        from .analyze import AnalysisSettings, run_analysis

        ctx.phase = "analysis"               # the simulation is over: a stop now interrupts at once
        try:
            ctx.stop.check()
            an = run_analysis(AnalysisSettings(mc_tables=500, seed=scenario.run["seed"]), run_dir / "analysis",
                              scenario.table)
        except (KeyboardInterrupt, Exception) as exc:
            # the stop raises KeyboardInterrupt wherever the analysis is; inside an extension module's import
            # that surfaces as that import's error (e.g. "ImportError: initialization failed"): a stop, too
            if not isinstance(exc, KeyboardInterrupt) and not ctx.stop.requested:
                raise
            ctx.phase = "stopping"
            campaign_report(run_dir, scenario, result, plant_truth(plant), None,
                            partial="interrupted during the analysis phase: the simulation results are complete, "
                                    "the numerical analysis is missing")
            raise KeyboardInterrupt from exc
        ctx.phase = "writing"
    report = campaign_report(run_dir, scenario, result, plant_truth(plant), an)
    return {"kind": kind, **{k: report[k] for k in ("identified", "truth", "truth_within_ci95", "validation",
                                                    "reductions")}}


def headline(summary: dict) -> list[str]:
    """A few human lines about a finished run."""
    lines = []
    if "identified" in summary:
        i, t = summary["identified"], summary["truth"]
        lines.append(f"identified Δr4 = {i['delta_r4_mm']:+.5f} ± {i['std_err_mm'][0]:.5f} mm (truth "
                     f"{t['delta_r4_mm']:+.5f}), Δr5 = {i['delta_r5_mm']:+.5f} ± {i['std_err_mm'][1]:.5f} mm "
                     f"(truth {t['delta_r5_mm']:+.5f})")
    def fmt(v, spec):
        return "—" if v is None else format(v, spec)

    for m in summary.get("validation", []):
        lines.append(f"{m['payload_kg']:6g} kg {m['controller']:<12s} {m['axis']:<5s} mean |err| "
                     f"{fmt(m['mean_abs_error_percent'], '.3f')} %  max |err| "
                     f"{fmt(m['max_abs_error_percent'], '.3f')} %  RMSE {math.degrees(m['rmse_rad']):.5f} deg")
    for r in summary.get("reductions", []):
        lines.append(f"{r['payload_kg']:6g} kg {r['controller']:<12s} {r['axis']:<5s} reduction of mean |err|: "
                     f"{fmt(r['mean_abs_error_reduction_percent'], '.2f')} %")
    return lines
