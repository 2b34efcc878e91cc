"""Regenerate the speed table of docs/speed.md from the JSON of a `twin bench` run (never edited by hand).

    python3 -m twin bench --json > bench.json && python3 scripts/speed_table.py bench.json

(or ``… --json | python3 scripts/speed_table.py -``). Replaces what lies between ``<!-- speed:begin -->`` and
``<!-- speed:end -->`` in docs/speed.md (``--readme`` for another file) with the machine the run was made on and
one row per figure: ours, the baseline measured side by side, the ratio, the target and whether the bench found
it met; and, when the file has ``<!-- layout:begin -->`` / ``<!-- layout:end -->`` markers and the run measured
them, the table of log layouts (chunk size × compression, ``bench/layout_bench.py``). The file is written
atomically (temp name + rename). Bad input: exit 2 with ``FILE: message``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

BEGIN, END = "<!-- speed:begin -->", "<!-- speed:end -->"
README = Path(__file__).resolve().parents[1] / "docs" / "speed.md"


class BadInput(Exception):
    pass


def _num(v, fmt: str) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and math.isinf(v):
        return "∞"
    return format(v, fmt)


def _rate(v) -> str:
    return "—" if v is None else f"{v / 1000:.0f} k/s"


def rows(r: dict) -> list[tuple]:
    """(figure, ours, baseline, ratio, target key or None) for every figure the run measured."""
    g = r.get
    out = []
    if "realtime_factor" in r:
        out.append(("real-time factor, 6 instances, 1 ms step, logging on, table moving (wall clock)",
                    f"{_num(1000.0 / r['realtime_factor'], '.0f')} µs/step", "real time: 1000 µs/step",
                    f"{_num(r['realtime_factor'], '.1f')}×", "realtime_factor"))
    # step figures: (ratio key, figure, our µs key, baseline µs key, ratio format)
    for key, figure, ours, base, fmt in (
            ("step_over_floor_ratio", "step with logging ÷ FMI-call floor (trivial pythonfmu FMUs, same calls), "
             "table moving", "step_us_with_logging", "fmi_floor_step_us", ".2f"),
            ("logging_overhead_ratio", "logging cost: step with ÷ without the MCAP logger",
             "step_us_with_logging", "step_us_without_logging", ".3f"),
            ("step_over_floor_ratio_holding", "the same, table holding one pose (models skip their bitwise fixed "
             "point; reported)", "step_us_with_logging_holding", "fmi_floor_step_us", ".2f"),
            ("master_overhead_ratio", "master on trivial FMUs ÷ minimal ctypes loop (same calls)",
             "master_step_us_trivial", "fmi_floor_step_us", ".3f")):
        if key in r:
            out.append((figure, f"{_num(g(ours), '.1f')} µs/step", f"{_num(g(base), '.1f')} µs/step",
                        _num(r[key], fmt), key))
    for key, name, theirs in (("vs_libcosim_ratio", "libcosimpy", "libcosim_step_us"),
                              ("vs_ecos_ratio", "ecospy", "ecos_step_us")):
        if key in r:
            out.append((f"vs {name} (same SSP, 1 ms, no logging, wall clock)",
                        f"{_num(g('ours_step_us'), '.0f')} µs/step",
                        f"{_num(g(theirs), '.0f')} µs/step", _num(r[key], ".2f"), key))
    if "system_fmu_over_master_ratio" in r:
        same = "" if g("system_fmu_same_numbers") else ", NOT the same numbers"
        out.append((f"HLTST.fmu (the system as one FMU) in fmpy ÷ our master, the same trajectory "
                    f"({_num(g('system_fmu_steps'), ',d')} steps){same}",
                    f"{_num(g('system_fmu_step_us'), '.0f')} µs/step",
                    f"{_num(g('system_fmu_master_step_us'), '.0f')} µs/step",
                    _num(r["system_fmu_over_master_ratio"], ".2f"), "system_fmu_over_master_ratio"))
    if "system_fmu_cache_off_over_on_ratio" in r:
        out.append(("HLTST.fmu with the loader's value cache off (`HLTST_FMU_VALUE_CACHE=0`) ÷ on (reported)",
                    f"{_num(g('system_fmu_step_us_cache_off'), '.0f')} µs/step",
                    f"{_num(g('system_fmu_step_us'), '.0f')} µs/step",
                    _num(r["system_fmu_cache_off_over_on_ratio"], ".2f"), None))
    for cache, state in (("off", "off: every call into Python"), ("on", "on")):
        key = f"loader_per_value_reads_over_batched_ratio_cache_{cache}"
        if key in r:
            out.append((f"a DoStep and {_num(g('loader_outputs_read'), 'd')} outputs read one per fmi2GetReal ÷ in "
                        f"one, through the loader, value cache {state} (reported)",
                        f"{_num(g(f'loader_step_get_1_us_cache_{cache}'), '.2f')} µs",
                        f"{_num(g(f'loader_step_get_n_us_cache_{cache}'), '.2f')} µs", _num(r[key], ".2f"), None))
    if "heatmap_over_arccos_ratio" in r:
        out.append((f"heat map E, {_num(g('heatmap_points'), ',d')} points ÷ numpy float64 arccos of as many",
                    f"{_num(g('heatmap_s', 0) * 1e3, '.2f')} ms", f"{_num(g('arccos_s', 0) * 1e3, '.2f')} ms",
                    _num(r["heatmap_over_arccos_ratio"], ".2f"), "heatmap_over_arccos_ratio"))
    if "heatmap_direct_over_arccos_ratio" in r:
        out.append(("heat map E by M9 at every point (`method=\"direct\"`) ÷ the same arccos",
                    f"{_num(g('heatmap_direct_s', 0) * 1e3, '.2f')} ms", f"{_num(g('arccos_s', 0) * 1e3, '.2f')} ms",
                    _num(r["heatmap_direct_over_arccos_ratio"], ".2f"), "heatmap_direct_over_arccos_ratio"))
    if "analysis_speedup" in r:
        out.append(("heat map E vs a plain Python double loop", f"{_num(g('heatmap_s', 0) * 1e3, '.2f')} ms",
                    "Python loop", f"{_num(r['analysis_speedup'], '.0f')}× faster", "analysis_speedup"))
        out.append(("heat map E, time", f"{_num(g('heatmap_s'), '.4f')} s", "—", "—", "heatmap_s"))
    if "mcap_messages_per_s" in r:
        out.append(("MCAP messages/s, logger end to end (encode + write)", _rate(r["mcap_messages_per_s"]), "—",
                    "—", "mcap_messages_per_s"))
    if "mcap_writer_messages_per_s" in r:
        out.append(("MCAP messages/s, writer (one message per call)", _rate(r["mcap_writer_messages_per_s"]),
                    f"mcap's Writer: {_rate(g('mcap_library_writer_messages_per_s'))}",
                    f"{_num(g('writer_speedup'), '.1f')}×", "mcap_writer_messages_per_s"))
    if "mcap_bytes_per_message_without_message_indexes" in r:   # ours: what the logger writes
        b = {True: g("mcap_bytes_per_message_with_message_indexes"),
             False: r["mcap_bytes_per_message_without_message_indexes"]}
        on = bool(g("log_message_indexes", False))
        moving = ", table moving" if "message_index_cost_ratio" in r else ""   # older benches: a held pose
        out.append((f"MCAP data bytes per message (chunks + message indexes ÷ messages){moving}",
                    f"{_num(b[on], '.1f')} B {'with' if on else 'without'} message indexes",
                    f"{_num(b[not on], '.1f')} B {'without' if on else 'with'} them",
                    _num(b[on] / b[not on], ".2f") if b[on] is not None and b[not on] else "—", None))
        if moving:
            out.append(("logged step with ÷ without message indexes, table moving",
                        f"{_num(g('logged_step_us_with_message_indexes'), '.1f')} µs/step",
                        f"{_num(g('logged_step_us_without_message_indexes'), '.1f')} µs/step",
                        _num(r["message_index_cost_ratio"], ".3f"), None))
    if "campaign_s" in r:
        out.append(("default campaign" + (" (reduced, --quick)" if g("campaign_reduced") else ""),
                    f"{_num(r['campaign_s'], '.0f')} s", "—", "—", "campaign_s"))
    if "sweep_speedup_2_workers" in r:
        out.append((f"sweep, {g('sweep_tasks', '?')} tables, 1 → 2 Dask workers",
                    f"{_num(g('sweep_s_2_workers'), '.1f')} s", f"{_num(g('sweep_s_1_worker'), '.1f')} s",
                    f"{_num(r['sweep_speedup_2_workers'], '.2f')}× speed-up", "sweep_speedup_2_workers"))
    sizes = sorted(int(k[len("replay_"):-len("s_peak_rss_mb")]) for k in r
                   if k.startswith("replay_") and k.endswith("s_peak_rss_mb"))
    for s in sizes:
        out.append((f"replay to Rerun, {s} s simulated ({_num(g(f'replay_{s}s_mcap_mb'), '.1f')} MB MCAP, default "
                    f"100 Hz; wall clock)", f"{_num(g(f'replay_{s}s_seconds'), '.1f')} s, peak RSS "
                    f"{_num(g(f'replay_{s}s_peak_rss_mb'), '.0f')} MB",
                    "—", f".rrd {_num(g(f'replay_{s}s_rrd_over_mcap'), '.2f')}× the MCAP", None))
    vsizes = r.get("verify_sizes_mb") or []
    for mb in vsizes:
        k = f"verify_{mb}mb"
        if f"{k}_mb_per_s" not in r:
            continue
        cpu, wall = g(f"{k}_mb_per_s_cpu_range") or [None, None], g(f"{k}_mb_per_s_wall_range") or [None, None]
        first = mb == vsizes[0] and "verify_mcap_reader_mb_per_s" in r
        out.append((f"`twin verify`, {_num(g(f'{k}_file_mb'), '.0f')} MB log ({_num(g(f'{k}_sim_s'), '.0f')} s "
                    f"simulated, table moving), every check; MB/s by CPU time (range of {g('verify_repeats', '?')} "
                    f"runs; wall clock)",
                    f"{_num(cpu[1], '.0f')} MB/s ({_num(cpu[0], '.0f')}–{_num(cpu[1], '.0f')}; wall "
                    f"{_num(wall[0], '.0f')}–{_num(wall[1], '.0f')}), peak RSS {_num(g(f'{k}_peak_rss_mb'), '.0f')} MB",
                    f"mcap's StreamReader, same checks: {_num(g('verify_mcap_reader_mb_per_s'), '.1f')} MB/s"
                    if first else "—",
                    f"{_num(g('verify_vs_mcap_reader_speedup'), '.1f')}× faster" if first else "—",
                    "verify_mb_per_s" if mb == g("verify_target_log_mb") else None))
    if "verify_cost_growth_ratio" in r and vsizes:
        out.append((f"`twin verify` CPU per MB, {vsizes[-1]} MB ÷ {vsizes[0]} MB log (linear)",
                    f"{_num(1 / g(f'verify_{vsizes[-1]}mb_mb_per_s'), '.4f')} s/MB",
                    f"{_num(1 / g(f'verify_{vsizes[0]}mb_mb_per_s'), '.4f')} s/MB",
                    _num(r["verify_cost_growth_ratio"], ".2f"), "verify_cost_growth_ratio"))
    for name in sorted({k[len("audit_"):-len("_audit_cpu_s")] for k in r
                        if k.startswith("audit_") and k.endswith("_audit_cpu_s")}):
        k = f"audit_{name}"
        what = "default campaign" if name == "campaign" else f"trajectory {name[len('traj'):]}"
        out.append((f"`twin audit`, {what} ({_num(g(f'{k}_sim_s'), '.0f')} s simulated, "
                    f"{_num(g(f'{k}_mcap_mb'), '.1f')} MB): CPU time; re-execution ÷ the run's own CPU time",
                    f"{_num(g(f'{k}_audit_cpu_s'), '.1f')} s ({_num(g(f'{k}_audit_cpu_s_per_sim_s'), '.3f')} s per "
                    f"simulated s, {_num(g(f'{k}_audit_cpu_s_per_mb'), '.3f')} s per MB); re-execution "
                    f"{_num(g(f'{k}_resim_cpu_s'), '.1f')} s",
                    f"the run: {_num(g(f'{k}_run_cpu_s'), '.1f')} s CPU (manifest wall clock "
                    f"{_num(g(f'{k}_run_manifest_wall_s'), '.1f')} s)",
                    _num(g(f"{k}_resim_over_run_cpu"), ".2f"), None))
        out.append((f"`twin audit` without re-execution, less its verify, ÷ verify ({what}; warm, then the first "
                    f"call in a fresh process, then the commands as run, imports included)",
                    f"{_num(g(f'{k}_rest_cpu_s'), '.2f')} s (`twin audit --no-resimulate`: "
                    f"{_num(g(f'{k}_cli_audit_no_resim_cpu_s'), '.1f')} s)",
                    f"verify: {_num(g(f'{k}_verify_cpu_s'), '.2f')} s (`twin verify`: "
                    f"{_num(g(f'{k}_cli_verify_cpu_s'), '.1f')} s)",
                    f"{_num(g(f'{k}_rest_over_verify'), '.2f')}; {_num(g(f'{k}_first_rest_over_verify'), '.2f')}; "
                    f"{_num(g(f'{k}_cli_rest_over_verify'), '.2f')}", None))
    if "audit_resim_over_run" in r:
        out.append(("`twin audit` re-execution ÷ the run's own CPU time, largest of the logs above",
                    "—", "—", _num(r["audit_resim_over_run"], ".2f"), "audit_resim_over_run"))
    if "audit_rest_over_verify" in r:
        out.append((f"`twin audit` without re-execution − its verify, ÷ verify, on the longest log above "
                    f"({g('audit_longest_log', '?')}: the cost per MB)",
                    "—", "—", _num(r["audit_rest_over_verify"], ".2f"), "audit_rest_over_verify"))
    if "log_bytes_per_sim_s_with_message_indexes" in r:
        w, wo = r["log_bytes_per_sim_s_with_message_indexes"], g("log_bytes_per_sim_s_without_message_indexes")
        out.append((f"log data bytes per simulated second, 1 kHz, table moving ({g('layout_default', '?')})",
                    f"{_num(w / 1e3, '.0f')} kB/s with message indexes ({_num(w * 3.6e-6, '.2f')} GB an hour)",
                    f"{_num(wo / 1e3, '.0f')} kB/s without ({_num(wo * 3.6e-6, '.2f')} GB an hour)"
                    if wo else "—", _num(w / wo, ".2f") if wo else "—", None))
    if "replay_rss_growth_ratio" in r and sizes:
        out.append((f"replay peak RSS, {sizes[-1]} s ÷ {sizes[0]} s simulated (memory bounded)",
                    f"{_num(g(f'replay_{sizes[-1]}s_peak_rss_mb'), '.0f')} MB",
                    f"{_num(g(f'replay_{sizes[0]}s_peak_rss_mb'), '.0f')} MB",
                    _num(r["replay_rss_growth_ratio"], ".2f"), "replay_rss_growth_ratio"))
    if "opcua_samples_per_s" in r:
        lossy = g("opcua_first_lossy_rate")
        out.append(("`twin shadow --opcua`: samples/s taken with none lost (7 values a sample, a separate server "
                    "process, logging on; wall clock)", f"{_num(r['opcua_samples_per_s'], '.0f')} samples/s",
                    "a 100 Hz controller: 100/s", f"{_num(r['opcua_samples_per_s'] / 100.0, '.1f')}×"
                    + (f" (lost at {lossy:g}/s)" if lossy else " (none lost at any rate: the server's limit)"),
                    "opcua_samples_per_s"))
    return out


def render(results: dict) -> str:
    if not isinstance(results, dict) or "machine" not in results:
        raise BadInput("not the JSON of `twin bench --json` (no 'machine' key)")
    targets = {t["key"]: t for t in results.get("targets", []) if isinstance(t, dict) and "key" in t}
    table = rows(results)
    if not table:
        raise BadInput("no benchmark figures in the JSON")
    run = "`twin bench --quick`" if results.get("quick") else "`twin bench` (full sizes)"
    lines = [BEGIN,
             f"Generated by `scripts/speed_table.py` from a {run} run on: {results.get('processor', '?')} "
             f"({str(results['machine']).split(',')[0]}), {results.get('cores', '?')} cores, "
             f"Python {results.get('python', '?')}. Step times are thread CPU time, fastest of "
             f"{results.get('step_rounds', '?')} interleaved rounds.",
             "",
             "| figure | ours | baseline | ratio | target | met |",
             "|---|---|---|---|---|---|"]
    for figure, ours, base, ratio, key in table:
        t = targets.get(key) if key else None
        target = t["target"] if t else "measured"
        met = ("yes" if t["met"] else "no") if t else "—"
        lines.append(f"| {figure} | {ours} | {base} | {ratio} | {target} | {met} |")
    lines.append(END)
    return "\n".join(lines)


LAYOUT_BEGIN, LAYOUT_END = "<!-- layout:begin -->", "<!-- layout:end -->"
_READERS = (("foxglove_full", "Foxglove, every message"), ("foxglove_window", "Foxglove, five 1 s windows (ms)"),
            ("mcap", "mcap (Python)"), ("ours_replay", "`twin replay`'s reader"), ("ours_read_log", "`read_log`"))


def render_layouts(results: dict) -> str | None:
    """The chunk size × compression table of ``bench/layout_bench.py`` (None when the run has none)."""
    grid = results.get("layout_grid")
    if not grid:
        return None
    readers = [(k, name) for k, name in _READERS if any(f"{k}_over_default" in row for row in grid)]
    lines = [LAYOUT_BEGIN,
             f"Generated by `scripts/speed_table.py` from the same run: {_num(results.get('layout_sim_s'), '.0f')} s "
             f"simulated per layout, the moving table; write and full-read times are CPU ms per simulated second, the "
             f"window reads CPU ms in all (fastest of the rounds); in brackets ÷ the default layout's (the median of "
             f"the rounds' ratios; for writing also the extra logger CPU per 1 ms step). Chosen by the bench (the "
             f"smallest log read at full speed by every reader, writing within its budget): "
             f"**{results.get('layout_choice') or 'none'}**.",
             "",
             "| layout | kB per simulated s | GB an hour | chunks | write | " +
             " | ".join(name for _, name in readers) + " | full speed |",
             "|---|---|---|---|---|" + "---|" * len(readers) + "---|"]
    for row in grid:
        cells = [f"{row['layout']}{' (default)' if row.get('default') else ''}",
                 _num(row["data_bytes_per_sim_s"] / 1e3, ".0f"), _num(row["gb_per_hour"], ".2f"),
                 str(row.get("chunks", "—")),
                 f"{_num(row['write_cpu_s_per_sim_s'] * 1e3, '.1f')} ({_num(row['write_over_default'], '.2f')}; "
                 f"{_num(row.get('write_extra_us_per_step'), '+.1f')} µs/step)"]
        for k, _ in readers:
            v = row.get(f"{k}_cpu_s" if k == "foxglove_window" else f"{k}_cpu_s_per_sim_s")
            cells.append("—" if v is None else f"{_num(v * 1e3, '.1f')} ({_num(row[f'{k}_over_default'], '.2f')})")
        cells.append("yes" if row.get("eligible") else "no")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append(LAYOUT_END)
    return "\n".join(lines)


def replace_block(text: str, block: str, name: str, begin: str = BEGIN, end: str = END) -> str:
    a, b = text.find(begin), text.find(end)
    if a < 0 or b < 0 or b < a:
        raise BadInput(f"{name}: no {begin} … {end} markers")
    return text[:a] + block + text[b + len(end):]


def write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bench_json", help="output of `twin bench --json` (- for stdin)")
    p.add_argument("--readme", type=Path, default=README, help="the file to update (default: the repo's docs/speed.md)")
    args = p.parse_args(argv)
    name = "<stdin>" if args.bench_json == "-" else args.bench_json
    try:
        try:
            raw = sys.stdin.read() if args.bench_json == "-" else Path(args.bench_json).read_text(encoding="utf-8")
        except OSError as exc:
            raise BadInput(f"{name}: {exc.strerror}") from None
        try:
            results = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise BadInput(f"{name}:{exc.lineno}: not JSON: {exc.msg}") from None
        try:
            block = render(results)
            layouts = render_layouts(results)
        except BadInput as exc:
            raise BadInput(f"{name}: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise BadInput(f"{name}: unexpected value in the bench JSON: {exc!r}") from None
        try:
            text = args.readme.read_text(encoding="utf-8")
        except OSError as exc:
            raise BadInput(f"{args.readme}: {exc.strerror}") from None
        text = replace_block(text, block, str(args.readme))
        if layouts is not None and LAYOUT_BEGIN in text:
            text = replace_block(text, layouts, str(args.readme), LAYOUT_BEGIN, LAYOUT_END)
        write_atomic(args.readme, text)
    except BadInput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.readme}: speed table updated ({len(block.splitlines()) - 5} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
