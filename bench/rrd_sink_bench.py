"""The .rrd writer of `twin replay`: Rerun's file sink writing into a pipe that twin drains into an atomic file
(``twin/log/rerun/rrd_file.py``, what the replay does) against Rerun's file sink writing the file itself
(``RecordingStream.save`` onto a temporary name, then a rename: the replay before issue 30), side by side on one
campaign log. Each replay runs in a fresh process, the two alternating; reports the median wall time, the median
CPU time (user + system, all threads: the wall clock swings with a shared machine's load) and the largest peak RSS
(VmHWM) of each, and their ratios.

    python3 -m bench.rrd_sink_bench [--quick] [--json]     # full: the default campaign's log, 3 rounds
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = """
import json, os, resource, sys, time
from pathlib import Path
import twin.log.rerun.replay as replay

class FileSinkItself:
    '''The replay's writer before issue 30: Rerun's file sink on a temporary name, renamed at the end.'''
    def __init__(self, rec, path, blueprint=None):
        self.rec, self.path = rec, Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        rec.save(str(self.tmp), default_blueprint=blueprint)
    def flush(self):
        self.rec.flush()
    def commit(self):
        self.rec.flush()
        self.rec.disconnect()
        os.replace(self.tmp, self.path)
    def abort(self):
        self.rec.disconnect()
        self.tmp.unlink(missing_ok=True)

if sys.argv[3] == "save":
    replay.RrdFile = FileSinkItself
from twin.runner.logtools.replay_scene import replay as run_replay
t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
run_replay(Path(sys.argv[1]), Path(sys.argv[2]))
wall, c1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
cpu = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)   # every thread: ours, Rerun's, the drain
hwm_kb = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print("RESULT " + json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": hwm_kb / 1024}))
"""


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def campaign_log(out: Path, quick: bool) -> Path:
    args = [sys.executable, "-m", "twin.cli", "campaign", "--out", str(out), "--json"]
    if quick:
        args += ["--set", "experiment.step_deg=2.5", "--set", "experiment.runs=5"]
    proc = subprocess.run(args, capture_output=True, text=True, env=_env(), cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"the campaign failed: {proc.stderr[-2000:]}")
    return next(Path(json.loads(proc.stdout)["run_dir"]).glob("*.mcap"))


def replay_once(log: Path, rrd: Path, how: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(log), str(rrd), how], capture_output=True, text=True,
                          env=_env(), cwd=ROOT)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"replay ({how}) of {log} failed: {proc.stderr[-2000:]}")
    return {**json.loads(line[0][7:]), "rrd_bytes": rrd.stat().st_size}


def bench_rrd_sink(quick: bool = False, rounds: int | None = None) -> dict:
    rounds = rounds or (2 if quick else 3)
    runs = {"pipe": [], "save": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log = campaign_log(tmp / "runs", quick)
        replay_once(log, tmp / "warm.rrd", "pipe")   # untimed: file caches warm for both
        for i in range(rounds):
            for how in (("pipe", "save") if i % 2 == 0 else ("save", "pipe")):
                rrd = tmp / f"{how}-{i}.rrd"
                runs[how].append(replay_once(log, rrd, how))
                rrd.unlink()
        mcap_mb = log.stat().st_size / 1e6
    out = {"rrd_sink_log_mcap_mb": mcap_mb, "rrd_sink_rounds": rounds}
    for how, rs in runs.items():
        out[f"rrd_{how}_s"] = statistics.median(r["wall_s"] for r in rs)
        out[f"rrd_{how}_cpu_s"] = statistics.median(r["cpu_s"] for r in rs)
        out[f"rrd_{how}_peak_rss_mb"] = max(r["peak_rss_mb"] for r in rs)
        out[f"rrd_{how}_mb"] = statistics.median(r["rrd_bytes"] for r in rs) / 1e6
    out["rrd_pipe_over_save_time_ratio"] = out["rrd_pipe_s"] / out["rrd_save_s"]
    out["rrd_pipe_over_save_cpu_ratio"] = out["rrd_pipe_cpu_s"] / out["rrd_save_cpu_s"]
    out["rrd_pipe_over_save_rss_ratio"] = out["rrd_pipe_peak_rss_mb"] / out["rrd_save_peak_rss_mb"]
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    res = bench_rrd_sink("--quick" in argv)
    res["bench_s"] = time.perf_counter() - t0
    if "--json" in argv:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:<34s} {v:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
