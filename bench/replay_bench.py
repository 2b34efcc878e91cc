"""Replay at scale: `twin replay` of trajectory logs of growing simulated length, each in a fresh process,
reporting wall seconds, peak RSS and the .rrd / .mcap sizes. Peak memory must not grow with the log's length
(the replay streams the log chunk by chunk).

    python3 -m bench.replay_bench [--quick] [--json]     # full: 10, 100, 1000 s simulated; quick: 5, 20, 50 s
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FULL_S = (10.0, 100.0, 1000.0)
QUICK_S = (5.0, 20.0, 50.0)

# Peak RSS from /proc/self/status VmHWM (this process's own high-water mark): getrusage's ru_maxrss also counts the
# parent's RSS at fork on Linux (it survives exec), which would hide the replay's own memory behind the bench's.
_CHILD = """
import json, resource, sys, time
from twin.cli import main
t0 = time.perf_counter()
rc = main(["replay", sys.argv[1], "--save", sys.argv[2]] + sys.argv[3:])
wall = time.perf_counter() - t0
try:
    hwm_kb = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
except (OSError, StopIteration):
    hwm_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print("RESULT " + json.dumps({"rc": rc, "replay_s": wall, "peak_rss_mb": hwm_kb / 1024}))
"""


def trajectory_toml(sim_s: float, period_s: float = 2.0) -> str:
    """A trajectory scenario of ``sim_s`` simulated seconds: a new target every ``period_s``."""
    n = max(1, int(sim_s // period_s))
    targets = [(2.0, -1.0), (-3.0, 2.5), (4.0, 3.0), (-1.5, -4.0), (0.0, 0.0)]
    points = ", ".join(f"[{i * period_s:.1f}, {targets[i % 5][0]}, {targets[i % 5][1]}]" for i in range(n))
    hold = max(0.5, sim_s - (n - 1) * period_s)
    return (f'name = "replay_bench_{int(sim_s)}s"\nkind = "trajectory"\n\n[run]\nseed = 0\nhold_s = {hold}\n\n'
            f'[controller]\nmode = "linear"\n\n[load]\npayload_kg = 1000.0\n\n[experiment]\npoints = [{points}]\n')


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def make_log(sim_s: float, out: Path) -> Path:
    scen = out / f"traj_{int(sim_s)}.toml"
    scen.write_text(trajectory_toml(sim_s))
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "run", str(scen), "--out", str(out / "runs"), "--json"],
                          capture_output=True, text=True, env=_env(), cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"trajectory run of {sim_s} s failed: {proc.stderr[-2000:]}")
    run_dir = Path(json.loads(proc.stdout)["run_dir"])
    return next(run_dir.glob("*.mcap"))


def replay_once(log: Path, rrd: Path, *extra: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(log), str(rrd), *extra], capture_output=True, text=True,
                          env=_env(), cwd=ROOT)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"replay of {log} failed: {proc.stderr[-2000:]}")
    return json.loads(line[0][7:])


def bench_replay(quick: bool = False) -> dict:
    sizes = QUICK_S if quick else FULL_S
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for s in sizes:
            log = make_log(s, tmp)
            rrd = tmp / f"{int(s)}.rrd"
            r = replay_once(log, rrd)
            key = f"replay_{int(s)}s"
            out[f"{key}_seconds"] = r["replay_s"]
            out[f"{key}_peak_rss_mb"] = r["peak_rss_mb"]
            out[f"{key}_mcap_mb"] = log.stat().st_size / 1e6
            out[f"{key}_rrd_over_mcap"] = rrd.stat().st_size / log.stat().st_size
            log.unlink()
            rrd.unlink()
    small, large = sizes[0], sizes[-1]
    out["replay_rss_growth_ratio"] = out[f"replay_{int(large)}s_peak_rss_mb"] / out[f"replay_{int(small)}s_peak_rss_mb"]
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    res = bench_replay("--quick" in argv)
    res["bench_s"] = time.perf_counter() - t0
    if "--json" in argv:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:<36s} {v:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
