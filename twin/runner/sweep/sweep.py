"""Sweeps on Dask distributed: many manufactured tables, one full campaign each.

A sweep file (TOML) names a base campaign scenario, tolerance classes and how to draw each table:

```toml
name = "sweep_tolerance"
base = "campaign.toml"          # relative to the sweep file
samples = 8                     # tables per class (--samples overrides)
seed = 0
spec_percent = 1.0              # a table is within spec when its max |error| ≤ this on both axes
[draw]
distribution = "uniform"        # δ ~ U(−t, t); "normal": δ ~ N(0, (t/3)²)
payload_kg = [2500.0, 2500.0]   # rated payload drawn uniformly from this range (default: the table's rated one)
[[classes]]
name = "pm0.03"
tolerance_mm = 0.03
[set]                           # --set overrides applied to every task's campaign
"experiment.runs" = 5
```

Every task draws δ41, δ42, δ51, δ52, a payload and a seed (plant and run), runs the campaign (identify →
compensate → validate; its own FMU instances in its worker process, its own run folder with MCAP log and
report) and returns its metrics. A task that fails (e.g. a drawn table for which a target is unreachable) is
recorded with its error; the others go on. Results are kept per task (``tasks/<task-id>.json``), so running
the same sweep again skips the tasks already done.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shutil
import traceback
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..inputs.scenario import NUM, Field, check_value
from ..inputs.toml_text import ScenarioError, array_table_line, line_of, parse_toml, read_input_text

#: Names become folder and file names (the sweep folder, task ids): the rule of run names, never a path.
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
MAX_SAMPLES = 10_000          # tables per class
MAX_CLASSES = 100
MAX_TASKS = 100_000           # samples × classes
MAX_SEED = 2**32 - 1
MAX_TOLERANCE_MM = 100.0
MAX_PAYLOAD_KG = 1e6


def _safe_name(v):
    return None if SAFE_NAME.fullmatch(v) else ("must be 1-64 characters of letters, digits, '_', '-', '.', not "
                                               "starting with '.' or '-' (it names a folder; never a path)")


def _samples(v):
    return None if 1 <= v <= MAX_SAMPLES else f"must be 1 … {MAX_SAMPLES}"


def _seed(v):
    return None if 0 <= v <= MAX_SEED else f"must be 0 … {MAX_SEED} (2^32 − 1)"


def _payload_range(v):
    ok = len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and
                             0 <= x <= MAX_PAYLOAD_KG for x in v) and v[0] <= v[1]
    return None if ok else f"must be [min, max] with 0 <= min <= max <= {MAX_PAYLOAD_KG:g}"


SWEEP_SCHEMA = {
    "": {"name": Field((str,), None, _safe_name), "base": Field((str,), "campaign.toml"),
         "samples": Field((int,), 8, _samples), "seed": Field((int,), 0, _seed),
         "spec_percent": Field(NUM, 1.0, lambda v: None if 0 < v <= 1000 else "must be > 0 and <= 1000"),
         "description": Field((str,), "")},
    "draw": {"distribution": Field((str,), "uniform", lambda v: None if v in ("uniform", "normal") else
                                   "must be 'uniform' or 'normal'"),
             "payload_kg": Field((list,), [2500.0, 2500.0], _payload_range)},
}
CLASS_FIELDS = {"name": Field((str,), None, _safe_name),
                "tolerance_mm": Field(NUM, None, lambda v: None if 0 <= v <= MAX_TOLERANCE_MM else
                                      f"must be 0 … {MAX_TOLERANCE_MM:g} mm")}


def _class_line(text: str, index: int, key: str | None) -> int | None:
    """Line of ``key`` in the index-th [[classes]] table (or of its header; or of an inline ``classes =``)."""
    return array_table_line(text, "classes", index, key) or line_of(text, "", "classes")


@dataclass
class Sweep:
    name: str
    base: Path
    samples: int
    seed: int
    spec_percent: float
    distribution: str
    payload_range_kg: tuple
    classes: list          # [(name, tolerance_mm)]
    overrides: list        # ["section.key=value", ...]
    source: str
    table_file: str | None = None   # --table: every campaign runs on this table (None: the base scenario's)


def load_sweep(path, samples: int | None = None, table_file: str | None = None) -> Sweep:
    """A sweep file, checked with its base scenario (on the table of ``table_file`` when given)."""
    path = Path(path)
    text = read_input_text(path, "a sweep file")
    data = parse_toml(text, str(path), "a sweep file")
    src = str(path)
    out = {"": {}, "draw": {}}
    for key, value in data.items():
        if key in ("classes", "set"):
            continue
        if isinstance(value, dict):
            if key != "draw":
                raise ScenarioError(src, key, line_of(text, key, None), "unknown section; known: draw, classes, set")
            for k, v in value.items():
                if k not in SWEEP_SCHEMA["draw"]:
                    raise ScenarioError(src, f"draw.{k}", line_of(text, "draw", k), "unknown key")
                out["draw"][k] = check_value(src, text, "draw", k, v, SWEEP_SCHEMA["draw"][k])
        elif key not in SWEEP_SCHEMA[""]:
            raise ScenarioError(src, key, line_of(text, "", key), f"unknown key; known: {', '.join(SWEEP_SCHEMA[''])}")
        else:
            out[""][key] = check_value(src, text, "", key, value, SWEEP_SCHEMA[""][key])
    if "name" not in out[""]:
        raise ScenarioError(src, "name", None, "missing value (required)")
    for section, fields_ in SWEEP_SCHEMA.items():
        for k, f in fields_.items():
            out[section].setdefault(k, f.default)
    raw_classes = data.get("classes", [])
    if not isinstance(raw_classes, list):
        raise ScenarioError(src, "classes", _class_line(text, 0, None), "must be [[classes]] tables")
    if len(raw_classes) > MAX_CLASSES:
        raise ScenarioError(src, "classes", _class_line(text, MAX_CLASSES, None), f"at most {MAX_CLASSES} classes")
    classes = []
    for i, c in enumerate(raw_classes):
        if not isinstance(c, dict) or set(c) != set(CLASS_FIELDS):
            extra = sorted(set(c) - set(CLASS_FIELDS)) if isinstance(c, dict) else []
            raise ScenarioError(src, f"classes[{i}]" + (f".{extra[0]}" if extra else ""),
                                _class_line(text, i, extra[0] if extra else None),
                                "needs exactly name and tolerance_mm")
        for k, f in CLASS_FIELDS.items():
            check_value(src, text, "", f"classes[{i}].{k}", c[k], f, line=_class_line(text, i, k))
        if c["name"] in (n for n, _ in classes):
            raise ScenarioError(src, f"classes[{i}].name", _class_line(text, i, "name"),
                                f"{c['name']!r} is used by an earlier class (names must differ)")
        classes.append((c["name"], float(c["tolerance_mm"])))
    if not classes:
        raise ScenarioError(src, "classes", None, "needs at least one [[classes]] entry")
    n_samples = out[""]["samples"] if samples is None else samples
    skey, sline = ("--samples", None) if samples is not None else ("samples", line_of(text, "", "samples"))
    if not 1 <= n_samples <= MAX_SAMPLES:
        raise ScenarioError(src, skey, sline, f"must be 1 … {MAX_SAMPLES}")
    if n_samples * len(classes) > MAX_TASKS:
        raise ScenarioError(src, skey, sline,
                            f"{n_samples} × {len(classes)} classes = {n_samples * len(classes)} tables; "
                            f"at most {MAX_TASKS}")
    sets = data.get("set", {})
    if not isinstance(sets, dict):
        raise ScenarioError(src, "set", None, "must be a table of \"section.key\" = value")
    overrides = [f"{k}={json.dumps(v)}" for k, v in sets.items()]
    base = (path.parent / out[""]["base"]).resolve()
    from ..inputs.scenario import load_scenario

    if not base.is_file():
        raise ScenarioError(src, "base", line_of(text, "", "base"), f"{base} is not a file")
    table = None
    if table_file is not None:
        from ..inputs.table_file import load_table

        table_file = str(Path(table_file).resolve())
        table = load_table(table_file)
    base_scenario = load_scenario(base, overrides, table)  # checked now, before anything runs
    if base_scenario.kind != "campaign":
        raise ScenarioError(src, "base", line_of(text, "", "base"), f"{base} is not a campaign scenario")
    d = out["draw"]
    rated = base_scenario.table.rated_payload_kg
    if "payload_kg" in (data.get("draw") or {}):   # stated: within what the scenario accepts for this table
        payload = tuple(float(x) for x in d["payload_kg"])
        if payload[1] > 2.0 * rated:
            raise ScenarioError(src, "draw.payload_kg", line_of(text, "draw", "payload_kg"),
                                f"must be at most 2x the rated {rated:g} kg of table {base_scenario.table.name!r}, "
                                f"got {payload[1]:g}")
    else:   # not stated: the table's own rated payload
        payload = (rated, rated)
    return Sweep(out[""]["name"], base, int(n_samples), out[""]["seed"], out[""]["spec_percent"],
                 d["distribution"], payload, classes, overrides, src, table_file)


def make_tasks(sweep: Sweep) -> list[dict]:
    """Deterministic task list: every draw depends on (seed, class, sample) only."""
    tasks = []
    for ci, (cname, tol) in enumerate(sweep.classes):
        for k in range(sweep.samples):
            rng = np.random.default_rng([sweep.seed, ci, k])
            if sweep.distribution == "uniform":
                deltas = rng.uniform(-tol, tol, 4)
            else:
                deltas = rng.normal(0.0, tol / 3.0, 4)
            lo, hi = sweep.payload_range_kg
            payload = float(rng.uniform(lo, hi)) if hi > lo else lo
            seed = int(rng.integers(0, 2**31 - 1))
            key = [sweep.name, cname, tol, k, deltas.tolist(), payload, seed, sweep.overrides]
            blob = json.dumps(key + ([sweep.table_file] if sweep.table_file else [])).encode()
            tasks.append({"task_id": f"{cname}-{k:04d}-{hashlib.sha256(blob).hexdigest()[:8]}", "class": cname,
                          "tolerance_mm": tol, "sample": k, "deltas_mm": [float(x) for x in deltas],
                          "payload_kg": payload, "seed": seed, "base": str(sweep.base),
                          "overrides": list(sweep.overrides), "table": sweep.table_file})
    return tasks


def run_task(task: dict, out_root: str, sign_key: str | None = None) -> dict:
    """One table: a full campaign in this (worker) process. Never raises: errors are part of the result.

    The run is written under ``runs/.tmp-<task-id>-<attempt>/`` and its folder renamed to ``runs/<run-id>`` when
    the run has ended; a folder of that name from an earlier, unrecorded attempt (a killed task, a worker that
    died after the rename) is replaced, never suffixed ``-r2``. Every attempt appends a line to
    ``tasks/<task-id>.attempts``, so a silent reschedule by Dask is counted."""
    from ...log.atomic import write_atomic, write_failure
    from ..experiments.campaign import preflight
    from ..experiments.run import execute
    from ..inputs.scenario import load_scenario

    root = Path(out_root)
    tasks_dir, runs = root / "tasks", root / "runs"
    try:
        tasks_dir.mkdir(parents=True, exist_ok=True)
        runs.mkdir(parents=True, exist_ok=True)
        attempt = _count_attempt(tasks_dir / f"{task['task_id']}.attempts")
    except OSError as exc:   # a full disk, a read-only folder: a failed task like any other (no result file)
        return {"task": task, "attempt": None, "status": "failed", "error": write_failure(exc)}
    d = task["deltas_mm"]
    sets = list(task["overrides"]) + [
        f"plant.delta_pitch_side1_mm={d[0]!r}", f"plant.delta_pitch_side2_mm={d[1]!r}",
        f"plant.delta_roll_side1_mm={d[2]!r}", f"plant.delta_roll_side2_mm={d[3]!r}",
        f"plant.seed={task['seed']}", f"run.seed={task['seed']}",
        f"experiment.payloads_kg=[0.0, {task['payload_kg']!r}]"]
    out = {"task": task, "attempt": attempt}
    tmp_root = runs / f".tmp-{task['task_id']}-{uuid.uuid4().hex[:8]}"
    try:
        table = None
        if task.get("table"):
            from ..inputs.table_file import load_table

            table = load_table(task["table"])
        scenario = load_scenario(task["base"], sets, table)
        preflight(scenario)
        res = execute(scenario, tmp_root, progress=False, analysis=False,
                      sign_key=Path(sign_key) if sign_key else None)
        final = _move_into_place(res.run_dir, runs / res.run_id)
        out.update(run_id=res.run_id, run_dir=str(final), status=res.status, error=res.error,
                   summary=res.summary)
    except Exception as exc:  # recorded, the sweep goes on
        out.update(status="failed", error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc(limit=3))
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    try:
        write_atomic(tasks_dir / f"{task['task_id']}.json", json.dumps(out, default=str))
    except OSError as exc:   # the result is not recorded: a rerun runs the task again
        out.update(status="failed", error=write_failure(exc))
    return out


def _count_attempt(path: Path) -> int:
    """Append one line for this attempt; the number of lines is the attempt number (1 = first). A failed append
    (a full disk) leaves no empty file behind."""
    try:
        with open(path, "a") as fh:
            fh.write(f"{os.getpid()}\n")
    except OSError:
        if path.exists() and path.stat().st_size == 0:
            path.unlink()
        raise
    with open(path) as fh:
        return sum(1 for _ in fh)


def _move_into_place(src: Path, dst: Path) -> Path:
    """Rename the finished run folder ``src`` to ``dst``, replacing an earlier incomplete one of that name."""
    if dst.exists():
        trash = dst.with_name(f".old-{dst.name}-{uuid.uuid4().hex[:8]}")
        os.rename(dst, trash)
        shutil.rmtree(trash, ignore_errors=True)
    os.rename(src, dst)
    return dst


def _load_done(path: Path, task: dict) -> tuple[dict | None, str | None]:
    """The recorded result of ``task``, or (None, why it cannot be used: then the task runs again)."""
    try:
        r = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        return None, f"{path}: unreadable ({type(exc).__name__}); the task runs again"
    ok = isinstance(r, dict) and isinstance(r.get("task"), dict) and r["task"].get("task_id") == task["task_id"] \
        and r.get("status") in ("ok", "failed", "fault", "interrupted")
    if ok and r["status"] == "ok":
        ok = isinstance(r.get("summary"), dict) and isinstance(r["summary"].get("validation"), list)
    if not ok:
        return None, f"{path}: not a result of task {task['task_id']}; the task runs again"
    if r["status"] == "interrupted":
        return None, None  # not an answer: run it again, silently
    return r, None


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    return {"n": int(v.size), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def aggregate(results: list[dict], spec_percent: float) -> dict:
    ok = [r for r in results if r.get("status") == "ok"]
    classes = list(dict.fromkeys(r["task"]["class"] for r in results))
    per_class = []
    worst = []
    for cname in classes:
        rs = [r for r in ok if r["task"]["class"] == cname]
        entry = {"class": cname, "tolerance_mm": next(r["task"]["tolerance_mm"] for r in results
                                                      if r["task"]["class"] == cname),
                 "tables": sum(1 for r in results if r["task"]["class"] == cname), "completed": len(rs),
                 "controllers": {}}
        if rs:
            ctrls = list(dict.fromkeys(m["controller"] for m in rs[0]["summary"]["validation"]))
            for c in ctrls:
                cd = {}
                loads = {"no_load" if m["payload_kg"] == 0 else "rated" for m in rs[0]["summary"]["validation"]}
                for load in [x for x in ("no_load", "rated") if x in loads]:   # a sweep may run one load only
                    maxes, maes = [], []
                    for r in rs:
                        ms = [m for m in r["summary"]["validation"] if m["controller"] == c and
                              ((m["payload_kg"] == 0) == (load == "no_load"))]
                        if not ms:   # this table's campaign validated no pose at this load
                            continue
                        maxes.append(max(m["max_abs_error_percent"] for m in ms))
                        maes.append(max(m["mean_abs_error_percent"] for m in ms))
                    within = [x <= spec_percent for x in maxes]
                    cd[load] = {"max_abs_error_percent": _stats(maxes), "mean_abs_error_percent": _stats(maes),
                                "yield": float(np.mean(within))}
                entry["controllers"][c] = cd
            comp = "compensated" if "compensated" in ctrls else ctrls[-1]
            for r in rs:
                m = max(x["max_abs_error_percent"] for x in r["summary"]["validation"] if x["controller"] == comp)
                worst.append((m, r["run_id"], cname, r["task"]["task_id"]))
        per_class.append(entry)
    worst.sort(reverse=True)
    return {"spec_percent": spec_percent, "classes": per_class,
            "worst_cases": [{"max_abs_error_percent": w[0], "run_id": w[1], "class": w[2], "task_id": w[3]}
                            for w in worst[:5]],
            "failures": [{"task_id": r["task"]["task_id"], "error": r.get("error")} for r in results
                         if r.get("status") != "ok"]}


def summary_lines(summary: dict) -> list[str]:
    """The lines ``twin sweep`` prints for a ``run_sweep`` summary: tables done, per class and controller the yield
    within the spec [%] at each load the campaigns validated and the p95 of the max |error| [%] at the heaviest,
    the worst cases, where the results are."""
    lines = [f"{summary['completed']} of {summary['tasks']} tables done ({summary['failed']} failed, "
             f"{summary['skipped_existing']} from an earlier run) on {summary['scheduler']}"]
    names = {"no_load": "no load", "rated": "rated"}
    for c in summary["classes"]:
        for ctrl, cd in c["controllers"].items():
            yields = ", ".join(f"{names[k]} {cd[k]['yield'] * 100:5.1f} %" for k in ("no_load", "rated") if k in cd)
            heaviest = "rated" if "rated" in cd else "no_load"
            lines.append(f"±{c['tolerance_mm']:g} mm {ctrl:<12s} yield within {summary['spec_percent']:g} %: {yields}; "
                         f"max |err| p95 {cd[heaviest]['max_abs_error_percent']['p95']:.3f} % at "
                         f"{'rated load' if heaviest == 'rated' else 'no load'}")
    for w in summary["worst_cases"][:3]:
        lines.append(f"worst: {w['max_abs_error_percent']:.3f} % ({w['class']}, run {w['run_id']})")
    lines.append(f"results: {summary['out']}/sweep.json")
    return lines


def run_sweep(sweep: Sweep, out: Path, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, sign_key: Path | None = None) -> dict:
    """Run every task not done yet on Dask (a LocalCluster of ``workers`` processes, or ``scheduler``);
    ``sign_key``: every table's log is signed with this private key file (a path the workers can read)."""
    from dask.distributed import Client, LocalCluster, as_completed

    from ...log.atomic import write_atomic
    from ..session.twin_system import ensure_fmus

    ensure_fmus()  # build once, here, before workers start using the build
    sweep_dir = Path(out) / sweep.name
    (sweep_dir / "tasks").mkdir(parents=True, exist_ok=True)
    (sweep_dir / "runs").mkdir(parents=True, exist_ok=True)
    _clean_temporaries(sweep_dir / "runs")   # attempts killed in an earlier sweep
    tasks = make_tasks(sweep)
    done, todo, warnings = [], [], []
    for t in tasks:
        p = sweep_dir / "tasks" / f"{t['task_id']}.json"
        if p.exists() or p.is_symlink():
            r, why = _load_done(p, t)
            if why:
                warnings.append(why)
                print(f"twin: warning: {why}", file=sys.stderr)
            if r is not None:
                done.append(r)
                continue
        todo.append(t)
    cluster = None
    if scheduler:
        client = Client(scheduler)
        address = scheduler
    else:
        import os

        n = workers or os.cpu_count() or 1
        # silence_logs: the workers' own log lines (a heartbeat that fails while the cluster closes after an
        # error, e.g. a full disk) would bury the one sentence twin prints; a task that fails is reported
        # through its future, in the results, not through the workers' log
        # the scheduler's HTTP endpoints (health, metrics) start even without the dashboard, on port 8787 by
        # default: a free port of 127.0.0.1 instead, so two sweeps at once do not meet there (distributed warns
        # "Port 8787 is already in use" onto stderr, around twin's own lines)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.CRITICAL)
        client = Client(cluster)
        address = "dask-local"
    results = list(done)
    try:
        futures = client.map(run_task, todo, out_root=str(sweep_dir), pure=False,
                             sign_key=str(sign_key) if sign_key else None) if todo else []
        bar = None
        if progress and futures:
            from tqdm import tqdm

            bar = tqdm(total=len(futures), desc=f"sweep {sweep.name}", unit="table", leave=False)
        for fut in as_completed(futures):
            try:
                results.append(fut.result())
            except Exception as exc:  # a worker died: record it
                results.append({"task": {"class": "?", "task_id": fut.key, "tolerance_mm": math.nan},
                                "status": "failed", "error": f"{type(exc).__name__}: {exc}"})
            if bar:
                bar.update(1)
        if bar:
            bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    _clean_temporaries(sweep_dir / "runs")   # attempts of workers that died during this sweep
    order = {t["task_id"]: i for i, t in enumerate(tasks)}
    results.sort(key=lambda r: order.get(r["task"]["task_id"], len(order)))
    ran = {t["task_id"] for t in todo}
    retries = {r["task"]["task_id"]: r["attempt"] - 1 for r in results
               if r["task"].get("task_id") in ran and isinstance(r.get("attempt"), int) and r["attempt"] > 1}
    summary = {"sweep": sweep.name, "tasks": len(tasks), "completed": sum(r.get("status") == "ok" for r in results),
               "failed": sum(r.get("status") != "ok" for r in results), "skipped_existing": len(done),
               "retries": sum(retries.values()), "retried_tasks": retries, "warnings": warnings,
               "scheduler": address, "out": str(sweep_dir), **aggregate(results, sweep.spec_percent)}
    write_atomic(sweep_dir / "sweep.json", json.dumps(summary, indent=2, default=str))
    return summary


def _clean_temporaries(runs: Path) -> None:
    """Remove the temporary folders of attempts that never finished (``.tmp-*``, ``.old-*``)."""
    for p in list(runs.glob(".tmp-*")) + list(runs.glob(".old-*")):
        shutil.rmtree(p, ignore_errors=True)
