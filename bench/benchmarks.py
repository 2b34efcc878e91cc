"""The benchmarks behind ``twin bench``: every figure is a ratio of two things measured side by side in this
run on this machine (ours vs. a baseline), never a number compared with a constant.

Keys (ratios are ours ÷ theirs unless named otherwise): realtime_factor, step_over_floor_ratio,
logging_overhead_ratio, master_overhead_ratio, vs_libcosim_ratio, vs_ecos_ratio, system_fmu_over_master_ratio
(HLTST.fmu in fmpy ÷ our master, same scenario: ``system_fmu_bench.py``), system_fmu_cache_off_over_on_ratio
(HLTST.fmu with the loader's value cache off ÷ on), loader_per_value_reads_over_batched_ratio_cache_off / _on
(``loader_call_bench.py``), fmu_build_s_cold / _cached and fmu_build_cold_over_cached_ratio (``build_bench.py``:
twin fmu build compiling its native loaders ÷ taking them from the cache), analysis_speedup, heatmap_over_arccos_ratio, heatmap_points_per_s, mcap_messages_per_s,
mcap_writer_messages_per_s, mcap_bytes_per_message, campaign_s, sweep_speedup_2_workers, verify_* and audit_*
(``bench/verify_bench.py``), log_* and layout_* (``bench/layout_bench.py``), replay_* (``bench/replay_bench.py``),
rrd_* (``bench/rrd_sink_bench.py``), opcua_* (``bench/opcua_bench.py``); ``targets``: every target with its value
and met.

Step times (the FMI-call floor, our master on trivial FMUs, the real system without and with the logger) are
measured interleaved in rounds, as the thread's CPU time (``time.thread_time``: the machine may be shared, and
time spent descheduled is not the code's), and each figure is the fastest round; the heat map, numpy's arccos and
the Python loop likewise in process CPU time (fastest of interleaved repeats). The real-time factor, the
libcosimpy/ecospy comparison, the campaign and the sweep are wall clock.
"""
from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from twin.core.analysis import independent_heat_map
from twin.core.geometry import PITCH
from twin.cosim.master import Master
from twin.cosim.ssp import read_ssp
from twin.fmu.common import ROOT
from twin.runner.outputs.logsetup import make_logger
from twin.runner.inputs.scenario import load_scenario
from twin.runner.session.twin_system import ORDER, ensure_fmus

TARGET = (math.radians(2.0), math.radians(-1.5))
#: the moving workload of ``bench_steps``: the target alternates between these every MOVE_EVERY steps (0.25 s),
#: so the cylinders never settle (a 3.5° move takes longer than that)
MOVING_TARGETS = ((math.radians(2.0), math.radians(-1.5)), (math.radians(-1.5), math.radians(2.0)))
MOVE_EVERY = 250


def _master(ssp, logger_dir=None, scenario=None, paths=None):
    m = Master(read_ssp(ssp), order=ORDER)
    logger = None
    if logger_dir is not None:
        logger = make_logger("bench", logger_dir, paths, scenario)
        m.observers.append(logger)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", TARGET[0])
    m.set_input("compensator", "target_roll_rad", TARGET[1])
    return m, logger


def _run_moving(m: Master, n: int) -> None:
    """n steps of ``m`` with the target switched between ``MOVING_TARGETS`` every ``MOVE_EVERY`` steps."""
    done = 0
    while done < n:
        k = min(n - done, MOVE_EVERY - m.step_index % MOVE_EVERY)
        pitch, roll = MOVING_TARGETS[(m.step_index // MOVE_EVERY) % 2]
        m.set_input("compensator", "target_pitch_rad", pitch)
        m.set_input("compensator", "target_roll_rad", roll)
        m.run(k)
        done += k


def _time_steps(m: Master, n: int) -> float:
    t0 = time.perf_counter()
    m.run(n)
    return time.perf_counter() - t0


def _floor_loop(m: Master, n: int) -> None:
    """The FMI calls of n steps of ``m`` (set inputs, doStep, get) in a minimal ctypes loop: no master."""
    insts = m._ordered
    t, h = m.time_s, m.step_s
    for _ in range(n):
        for inst in insts:
            c = inst.slave.component
            inst._set(c, inst.in_vrs, inst.n_in, inst._in_ptr)
            inst._do(c, t, h, 1)
            inst._get(c, inst.rec_vrs, inst.n_rec, inst.rec_ptr)
        t += h
    m.time_s = t


def _data_bytes(path: Path) -> tuple[int, int, int]:
    """(chunk bytes, message index bytes, messages) of an MCAP file, from its summary."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sum(c.chunk_length for c in summary.chunk_indexes)
    indexes = sum(c.message_index_length for c in summary.chunk_indexes)
    return chunks, indexes, summary.statistics.message_count


def bench_steps(steps: int, rounds: int = 9) -> dict:
    """Step cost of: the FMI-call floor (trivial FMUs of the same topology, minimal ctypes loop), our master on
    those trivial FMUs, the real system without and with the MCAP logger; interleaved rounds, fastest round.

    One untimed round of every workload comes first (the first rounds ran up to 1.5× slower: caches, the
    interpreter's specialisation, the CPU's clock). A round should be long against the logger's chunk period
    (~750 steps of this system per 1 MiB chunk): a round shorter than that may hold no chunk compression at all,
    and the fastest round would then leave it out. ``run_all`` uses 5000 steps a round.

    The real system runs two workloads. The headline figures (no suffix) are the moving one: the target switches
    every 0.25 s (``_run_moving``), so every model computes every step. ``*_holding`` holds one target
    (``TARGET``, reached within ~1.5 s of the 45 s measured): a table at rest, where the cylinders and the
    table skip their bitwise fixed point; reported, not judged (a campaign's holds rarely get there: ~4 % of
    its cylinder steps).
    """
    from bench.trivial import build_trivial

    paths = ensure_fmus()
    scenario = load_scenario(ROOT / "scenarios" / "trajectory_demo.toml")
    n = max(1, steps // rounds)
    with tempfile.TemporaryDirectory() as d:
        trivial = build_trivial(Path(d) / "trivial")
        triv, _ = _master(trivial["HLTST"])
        bare, _ = _master(paths["HLTST"])
        logged, logger = _master(paths["HLTST"], d, scenario, paths)
        hold_bare, _ = _master(paths["HLTST"])
        Path(d, "holding").mkdir()
        hold_logged, hold_logger = _master(paths["HLTST"], Path(d, "holding"), scenario, paths)
        masters = (triv, bare, logged, hold_bare, hold_logged)
        for m in masters:
            m.run(50)
        wall = {"logged": 0.0, "hold_logged": 0.0}
        runs = {"floor": lambda: _floor_loop(triv, n), "trivial_master": lambda: triv.run(n),
                "bare": lambda: _run_moving(bare, n), "logged": lambda: _run_moving(logged, n),
                "hold_bare": lambda: hold_bare.run(n), "hold_logged": lambda: hold_logged.run(n)}
        for fn in runs.values():   # warm-up, untimed
            fn()
        n0 = logger.message_count
        cpu = {key: [] for key in runs}
        for _ in range(rounds):
            for key, fn in runs.items():
                w0, c0 = time.perf_counter(), time.thread_time()
                fn()
                c1, w1 = time.thread_time(), time.perf_counter()
                cpu[key].append((c1 - c0) / n)
                if key in wall:
                    wall[key] += w1 - w0
        msgs_per_step = (logger.message_count - n0) / (n * rounds)
        for m in masters:
            m.terminate()
        logger.close()
        hold_logger.close()
        chunk_b, index_b, count = _data_bytes(logger.path)
        file_b = logger.path.stat().st_size
    best = {k: min(v) for k, v in cpu.items()}
    return {"realtime_factor": n * rounds * 1e-3 / wall["logged"],
            "realtime_factor_holding": n * rounds * 1e-3 / wall["hold_logged"],
            "step_us_with_logging": best["logged"] * 1e6, "step_us_without_logging": best["bare"] * 1e6,
            "fmi_floor_step_us": best["floor"] * 1e6, "master_step_us_trivial": best["trivial_master"] * 1e6,
            "step_over_floor_ratio": best["logged"] / best["floor"],
            "logging_overhead_ratio": best["logged"] / best["bare"],
            "step_us_with_logging_holding": best["hold_logged"] * 1e6,
            "step_us_without_logging_holding": best["hold_bare"] * 1e6,
            "step_over_floor_ratio_holding": best["hold_logged"] / best["floor"],
            "logging_overhead_ratio_holding": best["hold_logged"] / best["hold_bare"],
            "master_overhead_ratio": best["trivial_master"] / best["floor"],
            "step_median_us_with_logging": float(np.median(cpu["logged"])) * 1e6,
            "step_median_us_without_logging": float(np.median(cpu["bare"])) * 1e6,
            "fmi_floor_median_step_us": float(np.median(cpu["floor"])) * 1e6,
            "mcap_messages_per_s": (msgs_per_step / (best["logged"] - best["bare"])
                                    if best["logged"] > best["bare"] else float("inf")),
            "mcap_bytes_per_message": (chunk_b + index_b) / count, "mcap_file_bytes_per_message": file_b / count,
            "step_rounds": rounds, "steps_per_round": n}


def bench_message_indexes(steps: int, rounds: int = 5) -> dict:
    """The same logged run with and without MCAP message indexes: data bytes per message and step cost.

    Two logged masters, one writing message indexes and one not, run the moving workload of ``bench_steps``
    (``_run_moving``) in interleaved rounds of ``steps // rounds`` steps after one untimed round; the step cost is
    each one's fastest round (thread CPU time). Bytes per message = (chunk records + message index records) ÷
    messages, from each file's summary (attachments and summary excluded); ``*_holding`` are the same bytes for a
    table holding ``TARGET`` (its values repeat, so chunks compress far more while an index entry stays 16 B).
    ``log_message_indexes`` says whether the logger writes them (``mcap_log.INDEX_TYPES``)."""
    from mcap.writer import IndexType

    import twin.log.mcap_log as mcap_log

    paths = ensure_fmus()
    scenario = load_scenario(ROOT / "scenarios" / "trajectory_demo.toml")
    kinds = {"with": IndexType.ALL, "without": IndexType.ALL & ~IndexType.MESSAGE}
    chosen = mcap_log.INDEX_TYPES
    n = max(1, steps // rounds)
    with tempfile.TemporaryDirectory() as d:
        runs = {}
        try:
            for name, types in kinds.items():
                for hold in (False, True):
                    mcap_log.INDEX_TYPES = types   # read when the logger opens its file
                    folder = Path(d, name + ("_holding" if hold else ""))
                    folder.mkdir()
                    runs[name, hold] = _master(paths["HLTST"], folder, scenario, paths)
        finally:
            mcap_log.INDEX_TYPES = chosen
        for (_, hold), (m, _) in runs.items():   # warm-up, untimed
            m.run(n) if hold else _run_moving(m, n)
        cpu = {name: [] for name in kinds}
        for _ in range(rounds):
            for name in kinds:
                m = runs[name, False][0]
                c0 = time.thread_time()
                _run_moving(m, n)
                cpu[name].append((time.thread_time() - c0) / n)
        for name in kinds:
            runs[name, True][0].run(steps)
        sizes = {}
        for key, (m, logger) in runs.items():
            m.terminate()
            logger.close()
            sizes[key] = _data_bytes(logger.path)
    per = {key: (c + i) / count for key, (c, i, count) in sizes.items()}
    with_b, idx_b, _ = sizes["with", False]
    return {"mcap_bytes_per_message_with_message_indexes": per["with", False],
            "mcap_bytes_per_message_without_message_indexes": per["without", False],
            "mcap_bytes_per_message_with_message_indexes_holding": per["with", True],
            "mcap_bytes_per_message_without_message_indexes_holding": per["without", True],
            "mcap_message_index_share": idx_b / (with_b + idx_b),
            "logged_step_us_with_message_indexes": min(cpu["with"]) * 1e6,
            "logged_step_us_without_message_indexes": min(cpu["without"]) * 1e6,
            "message_index_cost_ratio": min(cpu["with"]) / min(cpu["without"]),
            "log_message_indexes": bool(chosen & IndexType.MESSAGE)}


def bench_writer(n: int, rounds: int = 3) -> dict:
    """Raw MCAP writer rate: our FastWriter vs mcap's Writer, same messages, zstd + CRCs; interleaved rounds,
    thread CPU time, fastest round."""
    import io

    from mcap.writer import CompressionType, Writer

    from twin.log.fastwriter import FastWriter

    best = {"mcap": 0.0, "fast": 0.0}
    data = bytes(126)
    for _ in range(rounds):
        for name, cls in (("mcap", Writer), ("fast", FastWriter)):
            w = cls(io.BytesIO(), compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
            w.start()
            cid = w.register_channel("/a", "protobuf", w.register_schema("x", "protobuf", b""))
            t0 = time.thread_time()
            for i in range(n):
                w.add_message(cid, i * 1000, data, i * 1000, i)
            best[name] = max(best[name], n / (time.thread_time() - t0))
            w.finish()
    return {"mcap_writer_messages_per_s": best["fast"], "mcap_library_writer_messages_per_s": best["mcap"],
            "writer_speedup": best["fast"] / best["mcap"]}


def _other(which: str, ssp: Path, stop_s: float) -> float:
    code = (f"import json; from twin.cosim.others import run_{which}; "
            f"r = run_{which}({str(ssp)!r}, {{('compensator', 'target_pitch_rad'): {TARGET[0]!r}, "
            f"('compensator', 'target_roll_rad'): {TARGET[1]!r}}}, {stop_s!r}, 0.001, [('table', 'pitch_rad')]); "
            f"print('RESULT' + json.dumps(r['wall_s'] / r['steps']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, cwd=ROOT)
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")]
    if not line:
        raise RuntimeError(f"{which} failed: {proc.stderr[-2000:]}")
    return json.loads(line[0][6:])


def bench_vs_others(stop_s: float, rounds: int = 2) -> dict:
    """Our master, libcosimpy and ecospy on the same SSP (wall clock, in rounds taken in turn; fastest round)."""
    paths = ensure_fmus()
    steps = int(round(stop_s / 1e-3))
    ours, lib, eco = [], [], []
    for _ in range(rounds):
        m, _ = _master(paths["HLTST"])
        ours.append(_time_steps(m, steps) / steps)
        m.terminate()
        lib.append(_other("libcosim", paths["HLTST"], stop_s))
        eco.append(_other("ecos", paths["HLTST"], stop_s))
    ours, lib, eco = min(ours), min(lib), min(eco)
    return {"vs_libcosim_ratio": ours / lib, "vs_ecos_ratio": ours / eco, "ours_step_us": ours * 1e6,
            "libcosim_step_us": lib * 1e6, "ecos_step_us": eco * 1e6}


def _loop_heat_map(strokes, deltas) -> list:
    """The baseline: a plain Python double loop over the same grid (math, no numpy)."""
    r, m, sm = PITCH.r_mm, PITCH.m_mm, PITCH.s_m_mm
    th = math.acos((r * r + m * m - sm * sm) / (2 * r * m))
    out = []
    for d in deltas:
        row = []
        for s in strokes:
            x = math.acos((r * r + m * m - s * s) / (2 * r * m)) - th
            rp = r + d
            xe = math.acos((rp * rp + m * m - s * s) / (2 * rp * m)) - th
            row.append((xe - x) / x * 100.0)
        out.append(row)
    return out


def bench_analysis(n: int, repeats: int = 31) -> dict:
    """The heat map of E over n δ × ~n strokes, interleaved with numpy's float64 arccos over as many points.

    Timed: the default path (a verified Chebyshev interpolant in δ, see ``independent_heat_map``), the direct
    path (M9 at every point: one arccos per point plus the argument and two scalings), and the arccos alone.
    """
    strokes = np.linspace(PITCH.s_min_mm, PITCH.s_max_mm, n)
    strokes = strokes[np.abs(strokes - PITCH.s_m_mm) > 1e-3]
    deltas = np.linspace(-0.5, 0.5, n)
    hm = independent_heat_map(PITCH, strokes, deltas)
    args = np.linspace(-0.999, 0.999, hm.values_percent.size)
    t_map, t_direct, t_acos = [], [], []
    clock = time.process_time  # CPU time of the process (all threads, should BLAS use several)
    for _ in range(repeats):  # interleaved: both heat map paths and numpy's float64 arccos over as many points
        t0 = clock()
        independent_heat_map(PITCH, strokes, deltas)
        t1 = clock()
        independent_heat_map(PITCH, strokes, deltas, method="direct")
        t2 = clock()
        np.arccos(args)
        t3 = clock()
        t_map.append(t1 - t0)
        t_direct.append(t2 - t1)
        t_acos.append(t3 - t2)
    t_vec, t_dir, t_arccos = min(t_map), min(t_direct), min(t_acos)
    t0 = clock()
    ref = _loop_heat_map(strokes.tolist(), deltas.tolist())
    t_loop = clock() - t0
    assert np.allclose(hm.values_percent, np.array(ref), rtol=1e-9, atol=1e-9)
    return {"analysis_speedup": t_loop / t_vec, "heatmap_points": int(hm.values_percent.size),
            "heatmap_s": t_vec, "heatmap_points_per_s": hm.values_percent.size / t_vec,
            "heatmap_over_arccos_ratio": t_vec / t_arccos, "arccos_s": t_arccos,
            "heatmap_direct_s": t_dir, "heatmap_direct_over_arccos_ratio": t_dir / t_arccos}


def bench_campaign(quick: bool, out_dir: Path | None = None) -> dict:
    """The default campaign (reduced with ``quick``), wall clock, written under ``out_dir`` (a new temporary folder
    when None)."""
    out_dir = out_dir if out_dir is not None else Path(tempfile.mkdtemp(prefix="twin-bench-"))
    args = [sys.executable, "-m", "twin.cli", "campaign", "--out", str(out_dir), "--json"]
    if quick:
        args += ["--set", "experiment.step_deg=2.5", "--set", "experiment.runs=5"]
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=1800)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"campaign_s": wall, "campaign_cpu_s": cpu, "campaign_reduced": quick}


def bench_sweep(tasks: int) -> dict:
    """Dask sweep wall time with 1 and with 2 local worker processes, same tasks (speed-up = t1 / t2)."""
    from twin.runner.sweep.sweep import Sweep, run_sweep

    base = ROOT / "scenarios" / "campaign.toml"
    sweep = Sweep("bench", base, tasks, 0, 1.0, "uniform", (2500.0, 2500.0), [("pm0.03", 0.03)],
                  ['experiment.runs=3', 'experiment.step_deg=5.0', 'experiment.controllers=["linear", "compensated"]'],
                  "bench")
    walls = {}
    for n in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = run_sweep(sweep, Path(d), workers=n, progress=False)
            walls[n] = time.perf_counter() - t0
            assert res["completed"] == tasks, res["failures"]
    return {"sweep_speedup_2_workers": walls[1] / walls[2], "sweep_s_1_worker": walls[1],
            "sweep_s_2_workers": walls[2], "sweep_tasks": tasks}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    import os

    return {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "processor": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()}


def run_all(quick: bool = False) -> dict:
    out = machine()
    out["quick"] = quick
    out.update(bench_steps(*((6000, 3) if quick else (45000, 9))))   # 2000 / 5000 steps a round
    out.update(bench_message_indexes(5000 if quick else 15000))   # 1000 / 3000 steps a round
    out.update(bench_writer(20_000 if quick else 70_000))
    out.update(bench_vs_others(1.0 if quick else 3.0))
    from bench.system_fmu_bench import bench_system_fmu  # HLTST.fmu in fmpy beside the master
    out.update(bench_system_fmu(quick))
    from bench.build_bench import bench_fmu_build  # twin fmu build with the loaders compiled or from the cache
    out.update(bench_fmu_build(quick))
    from bench.loader_call_bench import bench_loader_calls  # one FMI call through the loader, one value or many
    out.update(bench_loader_calls(quick))
    out.update(bench_analysis(300 if quick else 1000))
    import shutil

    from bench.layout_bench import bench_layouts   # the size of an hour, chunk size × compression
    from bench.longlog import RECORD_S, record_moving
    from bench.verify_bench import bench_audit, bench_verify   # verify and audit on long logs

    campaign_dir = Path(tempfile.mkdtemp(prefix="twin-bench-"))
    try:
        out.update(bench_campaign(quick, campaign_dir))
        rows = record_moving(int(round(RECORD_S * 1000)))   # the real system's rows the long logs repeat
        out.update(bench_verify(quick, rows))
        out.update(bench_layouts(quick, rows))
        out.update(bench_audit(quick, next(campaign_dir.glob("*/*.mcap"), None), out.get("campaign_cpu_s")))
    finally:
        shutil.rmtree(campaign_dir, ignore_errors=True)
    out.update(bench_sweep(2 if quick else 6))
    from bench.replay_bench import bench_replay  # replay at scale: bench/replay_bench.py
    out.update(bench_replay(quick))
    from bench.rrd_sink_bench import bench_rrd_sink  # the .rrd writer against Rerun's own file sink
    out.update(bench_rrd_sink(quick))
    from bench.opcua_bench import bench_opcua  # live shadow over OPC UA: bench/opcua_bench.py
    out.update(bench_opcua(quick))
    out["targets"] = check_targets(out)
    return out


TARGETS = [  # key, target text, check
    ("realtime_factor", "≥ 15", lambda v: v >= 15),
    ("step_over_floor_ratio", "≤ 2.0", lambda v: v <= 2.0),
    ("logging_overhead_ratio", "≤ 1.2", lambda v: v <= 1.2),
    ("master_overhead_ratio", "≤ 1.3", lambda v: v <= 1.3),
    ("vs_libcosim_ratio", "≤ 1.0", lambda v: v <= 1.0),
    ("vs_ecos_ratio", "≤ 1.0", lambda v: v <= 1.0),
    ("system_fmu_over_master_ratio", "≤ 1.0", lambda v: v <= 1.0),
    ("analysis_speedup", "≥ 100", lambda v: v >= 100),
    ("heatmap_s", "< 1 s for 10⁶ points", lambda v: v < 1.0),
    ("heatmap_over_arccos_ratio", "≤ 1.5", lambda v: v <= 1.5),
    ("mcap_messages_per_s", "≥ 250 000", lambda v: v >= 250_000),
    ("mcap_writer_messages_per_s", "≥ 250 000", lambda v: v >= 250_000),
    ("campaign_s", "< 300 s", lambda v: v < 300),
    ("sweep_speedup_2_workers", "near-linear (→ 2)", lambda v: v >= 1.6),
    ("replay_rss_growth_ratio", "≤ 1.5 for a log 100× (quick: 10×) as long", lambda v: v <= 1.5),
    ("opcua_samples_per_s", "≥ 500 (5× a 100 Hz controller)", lambda v: v >= 500),
    ("verify_mb_per_s", "≥ 50 MB/s (200 MB log; quick: 100 MB)", lambda v: v >= 50),
    ("verify_cost_growth_ratio", "≤ 1.25 (linear)", lambda v: v <= 1.25),
    ("audit_resim_over_run", "≤ 1.1", lambda v: v <= 1.1),
    ("audit_rest_over_verify", "≤ 1.0", lambda v: v <= 1.0),
]


def check_targets(results: dict) -> list[dict]:
    """Every target whose figure was measured: {key, value, target, met}."""
    return [{"key": key, "value": results[key], "target": target, "met": bool(ok(results[key]))}
            for key, target, ok in TARGETS if key in results]


def table(results: dict) -> str:
    targets = results.get("targets") or check_targets(results)
    lines = [f"machine: {results['machine']} ({results.get('processor', '?')})", "",
             f"{'figure':<28s} {'value':>14s}  {'target':<22s} met"]
    for t in targets:
        lines.append(f"{t['key']:<28s} {t['value']:>14.3f}  {t['target']:<22s} {'met' if t['met'] else 'NOT MET'}")
    shown = {t["key"] for t in targets} | {"targets", "layout_grid"}
    grid = results.get("layout_grid") or []
    if grid:
        lines += ["", f"{'layout':<18s} {'kB/s':>7s} {'GB/h':>6s} {'write':>6s}  read ÷ default layout (Foxglove full, "
                      f"windows, mcap, replay, read_log)"]
        for row in grid:
            ratios = " ".join(f"{row.get(k + '_over_default', float('nan')):5.2f}" for k in (
                "foxglove_full", "foxglove_window", "mcap", "ours_replay", "ours_read_log"))
            lines.append(f"{row['layout']:<18s} {row['data_bytes_per_sim_s'] / 1e3:7.1f} {row['gb_per_hour']:6.2f} "
                         f"{row['write_over_default']:6.2f}  {ratios}{'  (default)' if row['default'] else ''}")
    lines += ["", "details: " + ", ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in results.items() if k not in shown)]
    return "\n".join(lines)
