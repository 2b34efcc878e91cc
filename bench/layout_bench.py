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
- reading, each as CPU time: Foxglove's indexed reader (``bench/ts_read_speed.js``: @mcap/core's
  McapIndexedReader through node, CRCs validated) reading every message, and five 1 s windows of /fmu/table at
  10 … 90 % of the log (a panel seeking: it decompresses every chunk a window touches), timed together; mcap's
  Python reader (``make_reader().iter_messages()``, log time order); our replay's reader
  (``fastreader.iter_chunk_batches``, what ``twin replay`` streams) and ``reader.read_log`` (audit, identify,
  shadow).

Every layout is written and read once in each of ``ROUNDS`` rounds, in turn; a layout's figure is its fastest
round, and its ratio to the default layout the median over the rounds of the two measured in the same round
(a busy stretch of the shared machine slows both). A layout reads "at full speed" when every full read's ratio
is at most ``FULL_SPEED`` and Foxglove's window reads' at most ``WINDOW_SPEED``; ``layout_choice`` is the
smallest log (data bytes per simulated second) read at full speed whose writing costs at most ``WRITE_EXTRA_US``
more logger CPU per step than the default's (the logger runs inside every 1 ms step).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_S = 30.0
QUICK_LAYOUT_S = 10.0
#: rounds: each writes and reads every layout in turn (the first write is the log read in every round)
ROUNDS = 3
#: a full read whose time ÷ the default layout's (median of the rounds' ratios) is at most this reads "at full
#: speed" (only the decompression differs between layouts; every reader's per-message work does not)
FULL_SPEED = 1.15
#: the five 1 s window reads of Foxglove's reader at most this × the default's (a seek decompresses every chunk
#: a window touches: this is where the chunk size shows)
WINDOW_SPEED = 1.5
#: writing may cost at most this much more logger CPU per 1 ms step than the default layout's [µs] (~3 % of the
#: logged step: ``twin bench``'s logging cost ≤ 1.2 has ~5 µs of headroom)
WRITE_EXTRA_US = 2.0
KIB = 1024
#: (chunk size [bytes], compression, zstd level)
FULL_GRID = [(256 * KIB, "zstd", 1), (256 * KIB, "zstd", 3)] + \
            [(1024 * KIB, "zstd", lv) for lv in (1, 2, 3, 9)] + [(4096 * KIB, "zstd", lv) for lv in (1, 3, 9)] + \
            [(16384 * KIB, "zstd", 3), (1024 * KIB, "lz4", None), (1024 * KIB, "zstd", 19), (1024 * KIB, "none", None)]
QUICK_GRID = [(1024 * KIB, "zstd", 1), (1024 * KIB, "zstd", 2), (1024 * KIB, "zstd", 3), (4096 * KIB, "zstd", 3),
              (1024 * KIB, "lz4", None)]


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


def _write(tmp: Path, name: str, rows, sim_s: float, **layout) -> dict:
    from bench.longlog import write_long_log

    info = write_long_log(tmp, name, steps=int(round(sim_s * 1000)), rows=rows, **layout)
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
    from twin.log.reader import read_log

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
            info = _write(tmp, f"layout-{i}", rows, sim_s, chunk_size=chunk, compression=compression,
                          zstd_level=level if level is not None else mcap_log.ZSTD_LEVEL)
            logs.append(((chunk, compression, level), info))
        readers = ("foxglove_full", "foxglove_window", "mcap", "ours_replay", "ours_read_log")
        times = {k: {layout: [] for layout, _ in logs} for k in readers + ("write",)}
        for r in range(2 if quick else ROUNDS):
            for layout, info in logs:
                if r and layout[2] != 19:   # the same log written again (the same bytes): its write time this round
                    again = _write(tmp, f"again-{r}", rows, sim_s, chunk_size=layout[0], compression=layout[1],
                                   zstd_level=layout[2] if layout[2] is not None else mcap_log.ZSTD_LEVEL)
                    times["write"][layout].append(again["write_cpu_s"])
                    again["path"].unlink()
                    again["path"].with_name(again["path"].stem + ".manifest.json").unlink()
                elif not r:
                    times["write"][layout].append(info["write_cpu_s"])
                ts = _node_read(info["path"])
                if ts is not None:
                    times["foxglove_full"][layout].append(ts["full"]["cpu_s"])
                    times["foxglove_window"][layout].append(ts["window"]["cpu_s"])
                times["mcap"][layout].append(_mcap_read(info["path"]))
                a, b = _ours(info["path"])
                times["ours_replay"][layout].append(a)
                times["ours_read_log"][layout].append(b)
        measured = [k for k in readers if times[k][default]]
        table = []
        for layout, info in logs:
            row = {"layout": _name(*layout), "chunk_bytes_limit": layout[0], "compression": layout[1],
                   "zstd_level": layout[2], "default": layout == default, "chunks": info["chunks"],
                   "data_bytes_per_sim_s": (info["chunk_bytes"] + info["index_bytes"]) / info["sim_s"],
                   "gb_per_hour": (info["chunk_bytes"] + info["index_bytes"]) / info["sim_s"] * 3600 / 1e9}
            for k in measured + ["write"]:
                t, base = times[k][layout], times[k][default]
                per = 1.0 if k == "foxglove_window" else info["sim_s"]   # the windows: ms in all
                row[f"{k}_cpu_s" if k == "foxglove_window" else f"{k}_cpu_s_per_sim_s"] = min(t) / per
                row[f"{k}_over_default"] = _paired(t, base)
            row["write_cpu_s_per_sim_s"] = min(times["write"][layout]) / info["sim_s"]
            # extra logger CPU per 1 ms step [µs]: (s per simulated s) × 1e6 µs / 1000 steps
            row["write_extra_us_per_step"] = (min(times["write"][layout]) - min(times["write"][default])) / \
                info["sim_s"] * 1e3
            row["full_speed"] = all(row[f"{k}_over_default"] <= (WINDOW_SPEED if k == "foxglove_window"
                                                                  else FULL_SPEED) for k in measured)
            row["eligible"] = row["full_speed"] and row["write_extra_us_per_step"] <= WRITE_EXTRA_US
            table.append(row)
            info["path"].unlink()
    out["layout_grid"] = table
    out["layout_readers"] = measured
    ok = [r for r in table if r["eligible"]]
    choice = min(ok, key=lambda r: r["data_bytes_per_sim_s"]) if ok else None
    out["layout_choice"] = choice["layout"] if choice else None
    d = next(r for r in table if r["default"])
    out["layout_default_bytes_per_sim_s"] = d["data_bytes_per_sim_s"]
    if choice:
        out["layout_choice_over_default_bytes"] = choice["data_bytes_per_sim_s"] / d["data_bytes_per_sim_s"]
    return out


def _paired(times: list, base: list) -> float:
    """The median over rounds of time ÷ the default layout's in the same round (a round reads every layout in
    turn, so a slower or faster stretch of a shared machine cancels); one time against the median otherwise."""
    import statistics

    if len(times) == len(base):
        return statistics.median(t / b for t, b in zip(times, base))
    return statistics.median(times) / statistics.median(base)


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    print(json.dumps(bench_layouts("--quick" in argv), indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
