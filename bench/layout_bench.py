"""The size of an hour of log, and which chunk size and compression give the smallest log that the readers still
read at full speed.

Every log here is written by the real logger (``bench.longlog.write_long_log``) from the same rows of the real
system on the moving workload (~1.2 GB an hour at the default layout), ``LAYOUT_S`` simulated seconds each;
only the logger's chunk size (``mcap_log.CHUNK_SIZE``), compression (``mcap_log.COMPRESSION``, zstd level
``mcap_log.ZSTD_LEVEL``) and, for the first two rows, message indexes change. Per layout:

- bytes: data bytes per simulated second (chunks + message indexes, from the summary; the attachments and
  summary are a fixed ~1 MB per log) and that × 3600 s;
- writing: the logger's CPU time per simulated second (thread CPU of the write loop: encoding, compression,
  message indexes, writes);
- reading, each as CPU time per simulated second, fastest of ``READ_ROUNDS`` (the readers run in turn):
  Foxglove's indexed reader (``bench/ts_read_speed.js``: @mcap/core's McapIndexedReader through node, CRCs
  validated) reading every message, and five 1 s windows of /fmu/table at 10 … 90 % of the log (a panel
  seeking: it decompresses every chunk a window touches), timed together; mcap's Python reader (``make_reader().iter_messages()``, log
  time order); our replay's reader (``fastreader.iter_chunk_batches``, what ``twin replay`` streams) and
  ``replay.read_log`` (audit, identify, shadow).

A layout reads "at full speed" when every full read is within ``FULL_SPEED`` of the fastest layout's for that
reader and Foxglove's window reads within ``WINDOW_SPEED``; ``layout_choice`` is the smallest log (data bytes
per simulated second) read at full speed whose writing costs at most ``WRITE_BUDGET`` × the default layout's
(the logger runs inside every 1 ms step: ``twin bench``'s logging cost ≤ 1.2 is judged with it).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_S = 20.0
QUICK_LAYOUT_S = 10.0
READ_ROUNDS = 3
#: a full read within this of the fastest layout's time is "at full speed" (the rounds' spread on a shared machine
#: is ~±10 %: only the decompression differs between layouts, every reader's per-message work does not)
FULL_SPEED = 1.25
#: the five 1 s window reads of Foxglove's reader within this of the fastest layout's (a seek decompresses every
#: chunk the window touches: this is where the chunk size shows)
WINDOW_SPEED = 1.5
#: writing within this of the default layout's CPU time (the logger runs inside every 1 ms step)
WRITE_BUDGET = 1.25
KIB = 1024
#: (chunk size [bytes], compression, zstd level)
FULL_GRID = [(c, "zstd", lv) for c in (256 * KIB, 1024 * KIB, 4096 * KIB) for lv in (1, 3, 9)] + \
            [(16384 * KIB, "zstd", 3), (1024 * KIB, "lz4", None), (1024 * KIB, "zstd", 19), (1024 * KIB, "none", None)]
QUICK_GRID = [(1024 * KIB, "zstd", 1), (1024 * KIB, "zstd", 3), (4096 * KIB, "zstd", 3), (1024 * KIB, "lz4", None)]
#: writes of each layout's log (the fastest counts), except the slow zstd 19
WRITE_ROUNDS = 3


def _name(chunk: int, compression: str, level) -> str:
    size = f"{chunk // KIB} KiB" if chunk < 1024 * KIB else f"{chunk // (1024 * KIB)} MiB"
    return f"{size}, {compression}" + (f" {level}" if level is not None else "")


def _data_bytes(path: Path) -> tuple[int, int, int]:
    """(chunk bytes, message index bytes, chunks) from the summary."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    return (sum(c.chunk_length for c in s.chunk_indexes), sum(c.message_index_length for c in s.chunk_indexes),
            len(s.chunk_indexes))


def _write(tmp: Path, name: str, rows, sim_s: float, rounds: int = 1, **layout) -> dict:
    """The log of a layout, written ``rounds`` times (the same bytes each time); write_cpu_s the fastest."""
    from bench.longlog import write_long_log

    cpu = []
    for _ in range(rounds):
        info = write_long_log(tmp, name, steps=int(round(sim_s * 1000)), rows=rows, **layout)
        cpu.append(info["write_cpu_s"])
        if len(cpu) < rounds:
            info["path"].unlink()
            info["path"].with_name(info["path"].stem + ".manifest.json").unlink()
    info["write_cpu_s"] = min(cpu)
    info["chunk_bytes"], info["index_bytes"], info["chunks"] = _data_bytes(info["path"])
    return info


def _node_read(path: Path) -> dict | None:
    node = shutil.which("node")
    if node is None or not (ROOT / "tests" / "ts_reader" / "node_modules" / "@foxglove" / "wasm-lz4").is_dir():
        return None
    proc = subprocess.run([node, str(ROOT / "bench" / "ts_read_speed.js"), str(path), "/fmu/table", "1000000000"],
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"Foxglove's reader failed on {path}: {proc.stderr[-1500:]}")
    return json.loads(proc.stdout)


def _mcap_read(path: Path) -> float:
    from mcap.reader import make_reader

    t0 = time.process_time()
    with open(path, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages())
    dt = time.process_time() - t0
    if not n:
        raise RuntimeError(f"mcap's reader read no message of {path}")
    return dt


def _ours(path: Path) -> tuple[float, float]:
    from twin.log.fastreader import iter_chunk_batches
    from twin.log.replay import read_log

    t0 = time.process_time()
    for _ in iter_chunk_batches(path):
        pass
    t1 = time.process_time()
    read_log(path)
    return t1 - t0, time.process_time() - t1


def bench_layouts(quick: bool = False, rows=None) -> dict:
    from mcap.writer import IndexType

    import twin.log.mcap_log as mcap_log
    from bench.longlog import RECORD_S, record_moving

    sim_s = QUICK_LAYOUT_S if quick else LAYOUT_S
    grid = QUICK_GRID if quick else FULL_GRID
    rows = rows if rows is not None else record_moving(int(round(RECORD_S * 1000)))
    default = (mcap_log.CHUNK_SIZE, {mcap_log.CompressionType.ZSTD: "zstd", mcap_log.CompressionType.LZ4: "lz4"}.get(
        mcap_log.COMPRESSION, "none"), mcap_log.ZSTD_LEVEL if mcap_log.COMPRESSION == mcap_log.CompressionType.ZSTD
        else None)
    if default not in grid:
        grid = [default] + grid
    out = {"layout_sim_s": sim_s, "layout_default": _name(*default)}
    with tempfile.TemporaryDirectory(prefix="twin-layout-bench-") as tmp:
        tmp = Path(tmp)
        # with and without message indexes, the default layout
        sizes = {}
        for key, types in (("with", mcap_log.INDEX_TYPES | IndexType.MESSAGE),
                           ("without", mcap_log.INDEX_TYPES & ~IndexType.MESSAGE)):
            info = _write(tmp, f"idx-{key}", rows, sim_s, index_types=types)
            sizes[key] = (info["chunk_bytes"] + info["index_bytes"]) / info["sim_s"]
            out[f"log_bytes_per_sim_s_{key}_message_indexes"] = sizes[key]
            out[f"log_file_bytes_{key}_message_indexes"] = info["bytes"]
            out[f"log_gb_per_hour_{key}_message_indexes"] = sizes[key] * 3600 / 1e9
            info["path"].unlink()
        out["log_message_index_share"] = 1 - sizes["without"] / sizes["with"]
        logs = []
        for i, (chunk, compression, level) in enumerate(grid):
            info = _write(tmp, f"layout-{i}", rows, sim_s, 1 if level == 19 else WRITE_ROUNDS, chunk_size=chunk,
                          compression=compression, zstd_level=level if level is not None else mcap_log.ZSTD_LEVEL)
            logs.append(((chunk, compression, level), info))
        reads = {k: {} for k in ("foxglove_full", "foxglove_window", "mcap", "ours_replay", "ours_read_log")}
        for _ in range(READ_ROUNDS):
            for layout, info in logs:
                ts = _node_read(info["path"])
                if ts is not None:
                    for k, part in (("foxglove_full", "full"), ("foxglove_window", "window")):
                        reads[k][layout] = min(reads[k].get(layout, float("inf")), ts[part]["cpu_s"])
                m = _mcap_read(info["path"])
                reads["mcap"][layout] = min(reads["mcap"].get(layout, float("inf")), m)
                a, b = _ours(info["path"])
                reads["ours_replay"][layout] = min(reads["ours_replay"].get(layout, float("inf")), a)
                reads["ours_read_log"][layout] = min(reads["ours_read_log"].get(layout, float("inf")), b)
        best = {k: min(v.values()) for k, v in reads.items() if v}
        default_write = next(info["write_cpu_s"] for layout, info in logs if layout == default)
        table = []
        for layout, info in logs:
            row = {"layout": _name(*layout), "chunk_bytes_limit": layout[0], "compression": layout[1],
                   "zstd_level": layout[2], "default": layout == default,
                   "data_bytes_per_sim_s": (info["chunk_bytes"] + info["index_bytes"]) / info["sim_s"],
                   "gb_per_hour": (info["chunk_bytes"] + info["index_bytes"]) / info["sim_s"] * 3600 / 1e9,
                   "write_cpu_s_per_sim_s": info["write_cpu_s"] / info["sim_s"], "chunks": info["chunks"]}
            for k, v in reads.items():
                if layout in v:   # full reads per simulated second of log; the windows: the five reads' total
                    row[f"{k}_cpu_s" if k == "foxglove_window" else f"{k}_cpu_s_per_sim_s"] = \
                        v[layout] if k == "foxglove_window" else v[layout] / info["sim_s"]
                    row[f"{k}_over_best"] = v[layout] / best[k]
            row["full_speed"] = all(row.get(f"{k}_over_best", 1.0) <= (WINDOW_SPEED if k == "foxglove_window"
                                                                         else FULL_SPEED) for k in reads if reads[k])
            row["write_over_default"] = info["write_cpu_s"] / default_write
            row["eligible"] = row["full_speed"] and row["write_over_default"] <= WRITE_BUDGET
            table.append(row)
            info["path"].unlink()
    out["layout_grid"] = table
    out["layout_readers"] = [k for k in reads if reads[k]]
    ok = [r for r in table if r["eligible"]]
    choice = min(ok, key=lambda r: r["data_bytes_per_sim_s"]) if ok else None
    out["layout_choice"] = choice["layout"] if choice else None
    d = next(r for r in table if r["default"])
    out["layout_default_bytes_per_sim_s"] = d["data_bytes_per_sim_s"]
    if choice:
        out["layout_choice_over_default_bytes"] = choice["data_bytes_per_sim_s"] / d["data_bytes_per_sim_s"]
    return out


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    print(json.dumps(bench_layouts("--quick" in argv), indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
