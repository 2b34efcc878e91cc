"""Long logs for the benches, cheaply: the real logger writing many steps of the real system's channels.

Simulating an hour of the twin takes ~5 min of CPU here, so a long log is made in two parts:

1. the real system (the project's FMUs on its master) runs ``record_s`` simulated seconds of the moving
   workload of ``twin bench`` (the target switches every 0.25 s between two poses 3.5° apart, so every model
   computes every step and the cylinders never settle: the least compressible a 1 kHz twin's log gets, ~1.2 GB
   an hour with message indexes), and every step's recorded values (``master.values``) are kept;
2. the real logger (``logsetup.make_logger``: the run's metadata, the attachments, /params at step 0, the /tf
   transform) writes those rows again and again, step after step, through its observer interface
   (``on_step``) until the log has the size asked for: sequences and log times run on (step k at k ms), the
   values repeat every ``record_s``.

A chunk holds ~0.8 s of steps, far less than ``record_s``, so every chunk compresses like a chunk of a real
run; the bytes per simulated second are those of the real system (``twin bench`` reports both). The log is a
finished log of this twin (``report.json`` attached, ``run_end``, manifest) that ``twin verify`` passes; it is
not the output of one simulation (its values jump back every ``record_s``), so ``twin audit``'s re-execution
would refuse it: the audit is measured on real runs (``bench.verify_bench.bench_audit``).

    python3 -m bench.longlog OUT_DIR --mb 200      # writes OUT_DIR/longlog-200mb.mcap and its manifest
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from twin.cosim.master import Master
from twin.cosim.ssp import read_ssp
from twin.fmu.common import ROOT
from twin.runner.outputs.logsetup import make_logger
from twin.runner.inputs.scenario import load_scenario
from twin.runner.session.twin_system import ORDER, ensure_fmus

#: simulated seconds of the real system recorded and then repeated [s]
RECORD_S = 60.0


class _Recorder:
    """Observer keeping a copy of ``master.values`` after every step."""

    def __init__(self, n_steps: int, n_values: int):
        self.rows = np.empty((n_steps, n_values))
        self.n = 0

    def on_start(self, master) -> None:
        pass

    def on_step(self, master) -> None:
        if self.n < len(self.rows):
            self.rows[self.n] = master.values
            self.n += 1

    def on_end(self, master, status) -> None:
        pass


def record_moving(steps: int, paths=None) -> np.ndarray:
    """``steps`` rows of ``master.values`` of the real system on ``benchmarks._run_moving``'s workload."""
    from bench.benchmarks import TARGET, _run_moving

    paths = paths or ensure_fmus()
    m = Master(read_ssp(paths["HLTST"]), order=ORDER)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", TARGET[0])
    m.set_input("compensator", "target_roll_rad", TARGET[1])
    rec = _Recorder(steps, m.values.size)
    m.observers.append(rec)
    _run_moving(m, steps)
    m.terminate()
    return rec.rows


def write_long_log(out_dir: Path, name: str, *, mb: float | None = None, steps: int | None = None,
                   rows: np.ndarray | None = None, paths=None, index_types=None, chunk_size: int | None = None,
                   compression: str | None = None, zstd_level: int | None = None) -> dict:
    """Write ``out_dir/<name>.mcap`` with the real logger: ``steps`` steps, or as many as make ``mb`` MB
    (checked after every chunk, so the file ends within one chunk of it). ``rows``: the values to repeat
    (default: ``record_moving`` of ``RECORD_S``). ``index_types``, ``chunk_size``, ``compression`` (``"zstd"``,
    ``"lz4"``, ``"none"``), ``zstd_level``: the logger's layout settings for this log (default: the logger's
    own). Returns path, steps, sim_s, bytes, messages and write_cpu_s (the thread CPU time of writing the steps:
    the logger's ``on_step`` calls and the last chunk)."""
    import twin.log.mcap_log as mcap_log
    from mcap.writer import CompressionType

    if (mb is None) == (steps is None):
        raise ValueError("give mb or steps")
    paths = paths or ensure_fmus()
    if rows is None:
        rows = record_moving(int(round(RECORD_S * 1000)), paths)
    scenario = load_scenario(ROOT / "scenarios" / "trajectory_demo.toml")
    m = Master(read_ssp(paths["HLTST"]), order=ORDER)
    saved = (mcap_log.INDEX_TYPES, mcap_log.CHUNK_SIZE, mcap_log.ZSTD_LEVEL, mcap_log.COMPRESSION)
    try:   # the logger reads these when it opens its file
        if index_types is not None:
            mcap_log.INDEX_TYPES = index_types
        if chunk_size is not None:
            mcap_log.CHUNK_SIZE = int(chunk_size)
        if zstd_level is not None:
            mcap_log.ZSTD_LEVEL = int(zstd_level)
        if compression is not None:
            mcap_log.COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                    "none": CompressionType.NONE}[compression]
        logger = make_logger(name, Path(out_dir), paths, scenario)
    finally:
        mcap_log.INDEX_TYPES, mcap_log.CHUNK_SIZE, mcap_log.ZSTD_LEVEL, mcap_log.COMPRESSION = saved
    m.observers.append(logger)
    m.initialize()             # the logger writes its header records and step 0
    values, h = m.values, m.step_s
    limit = None if mb is None else mb * 1e6
    n_rows = len(rows)
    k = 0
    on_step = logger.on_step
    c0 = time.thread_time()
    while True:
        if steps is not None and k >= steps - 1:
            break
        if limit is not None and k % 1000 == 0 and logger.path.stat().st_size >= limit:
            break
        values[:] = rows[k % n_rows]
        k += 1
        m.step_index = k
        m.time_s = k * h
        on_step(m)
    logger.end_simulation()
    loop_cpu_s = time.thread_time() - c0
    report = {"kind": "bench long log", "steps": logger.step_count, "recorded_rows": n_rows,
              "note": "rows of the real system repeated by bench/longlog.py"}
    logger.attach_report(json.dumps(report, indent=1).encode())
    logger.close()
    m.observers.remove(logger)
    m.terminate()
    return {"path": logger.path, "steps": logger.step_count, "sim_s": logger.step_count * h,
            "bytes": logger.path.stat().st_size, "messages": logger.message_count, "write_cpu_s": loop_cpu_s}


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python3 -m bench.longlog", description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--mb", type=float, default=200.0)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    r = write_long_log(a.out, f"longlog-{a.mb:g}mb", mb=a.mb)
    print(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in r.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
