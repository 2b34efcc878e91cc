"""``twin verify`` and ``twin audit`` on long logs: throughput, linearity, and the same checks done with mcap's
own reader; the audit's cost per simulated second and per MB, split into its re-execution and the rest.

verify: logs of 20, 200 and 1000 MB (quick: 20 and 100) written by the real logger from rows of the real
system (``bench.longlog``: the moving table, ~1.2 GB an hour). Each is verified in a fresh process, three
times (``REPEATS``), timing the ``verify()`` call only (process CPU and wall clock; the file is in the page
cache, just written) and reading the process's peak RSS. Reported: MB/s by CPU time (the fastest run; the
machine is shared, and time spent descheduled is not the code's) and by wall clock (range), and the cost per
MB of the largest log over the smallest (linear: ~1). Baseline, side by side on the smallest log: the same
checks (``verify.check_scan``) on a ``Scan`` filled by mcap's ``StreamReader`` (chunk and data-section CRCs
validated by mcap, every record parsed by it; it skips attachment CRCs, which ours also checks).

audit: real runs (``twin run`` of a trajectory of 20 s, and of 200 s in full mode, the bench's moving-target
trajectory of ``replay_bench``; plus the default campaign's log and CPU time when ``run_all`` has them). For
each, in a fresh process, CPU time of: ``verify`` and ``audit(resimulate=False)`` (first calls: ``first_*``),
both again (warm: the cost of the work, without the process's first-use costs), and the full ``audit``; the
re-execution is the full audit minus the warm one without it, compared with the run's own CPU time (measured when the bench ran it) and its
manifest ``wall_clock_s``; the rest of the audit is the audit without re-execution minus its verify, compared
with verify (judged warm, on the longest log: a cost per MB; the fits and the analysis the audit redoes are a
fixed cost). The same two commands are also timed as a user runs them (``twin verify LOG``, ``twin audit LOG
--no-resimulate`` in fresh processes, imports included: ``cli_*``).
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FULL_MB = (20, 200, 1000)
QUICK_MB = (20, 100)
REPEATS = 3

_VERIFY_CHILD = """
import json, sys, time
from twin.log.verify import verify
t0, c0 = time.perf_counter(), time.process_time()
checks = verify(sys.argv[1])
c1, t1 = time.process_time(), time.perf_counter()
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print("RESULT " + json.dumps({"ok": all(c.ok for c in checks), "cpu_s": c1 - c0, "wall_s": t1 - t0,
                              "peak_rss_mb": hwm / 1024, "checks": [c.name for c in checks]}))
"""

_MCAP_CHILD = """
import json, sys, time
sys.path.insert(0, sys.argv[2])
from bench.verify_bench import scan_with_mcap
from twin.log.verify import check_scan
t0, c0 = time.perf_counter(), time.process_time()
checks = check_scan(sys.argv[1], scan_with_mcap(sys.argv[1]))
c1, t1 = time.process_time(), time.perf_counter()
print("RESULT " + json.dumps({"ok": all(c.ok for c in checks), "cpu_s": c1 - c0, "wall_s": t1 - t0,
                              "checks": [c.name for c in checks]}))
"""

_AUDIT_CHILD = """
import json, sys, time
from twin.log.verify import verify
from twin.runner.logtools.audit import audit
p = sys.argv[1]
out = {}
for key, fn in (("verify_first", lambda: all(c.ok for c in verify(p))),
                ("audit_no_resim_first", lambda: audit(p, False)["ok"]),
                ("verify", lambda: all(c.ok for c in verify(p))), ("audit_no_resim", lambda: audit(p, False)["ok"]),
                ("audit", lambda: audit(p, True)["ok"])):
    t0, c0 = time.perf_counter(), time.process_time()
    ok = fn()
    out[key] = {"ok": bool(ok), "cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0}
print("RESULT " + json.dumps(out))
"""


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _child(code: str, *args: str, timeout: float = 3600) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=_env(), cwd=ROOT,
                          timeout=timeout)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"bench child failed: {proc.stderr[-2000:]}")
    return json.loads(line[0][7:])


def scan_with_mcap(path):
    """A ``verify.Scan`` of the file filled by mcap's own ``StreamReader`` (validate_crcs: every chunk's CRC and
    the data-section CRC; every record parsed by mcap, messages one by one), with the same facts for the
    ``indexes`` check (each record's offset from the sizes of the records before it, each message's position in
    its chunk from the sizes of the records before it there)."""
    import numpy as np
    from mcap.data_stream import RecordBuilder
    from mcap.records import (Attachment, Channel, Chunk, ChunkIndex, DataEnd, Footer, Message, MessageIndex,
                              Metadata, Schema, Statistics)
    from mcap.stream_reader import StreamReader, breakup_chunk

    from twin.log.verify import Scan

    def size(rec) -> int:
        if isinstance(rec, Chunk):
            return 9 + 28 + 4 + len(rec.compression.encode()) + 8 + len(rec.data)
        if isinstance(rec, Message):
            return 9 + 22 + len(rec.data)
        b = RecordBuilder()
        rec.write(b)
        return len(b.end())

    def take_chunk(at, chunk, facts, index_records):
        pos, chans, logs, p = [], [], [], 0
        for r in breakup_chunk(chunk, validate_crc=True):
            if isinstance(r, Message):
                seqs.setdefault(r.channel_id, []).append(r.sequence)
                times.setdefault(r.channel_id, []).append(r.log_time)
                pos.append(p)
                chans.append(r.channel_id)
                logs.append(r.log_time)
            elif isinstance(r, Schema):
                s.schemas[r.id] = r
            elif isinstance(r, Channel):
                s.channels[r.id] = r
            p += size(r)
        s.chunks_ok += 1
        position, channel = np.array(pos, dtype=np.int64), np.array(chans, dtype=np.uint16)
        log_time = np.array(logs, dtype=np.uint64)
        groups = [(int(c), position[channel == c], log_time[channel == c]) for c in np.unique(channel).tolist()]
        facts.add_chunk(at, size(chunk), chunk.message_start_time, chunk.message_end_time, chunk.compression,
                        len(chunk.data), chunk.uncompressed_size, position, channel, log_time, groups,
                        index_records)

    path = Path(path)
    s = Scan(bytes_total=path.stat().st_size)
    facts = s.indexes
    seqs, times = {}, {}
    at, pending, index_records = 8, None, []
    with open(path, "rb") as fh:
        for rec in StreamReader(fh, validate_crcs=True, emit_chunks=True).records:
            n = size(rec) if not isinstance(rec, (Attachment, Metadata)) else None
            if isinstance(rec, MessageIndex) and pending is not None:
                b = RecordBuilder()
                rec.write(b)
                index_records.append((at, b.end()[9:]))
            elif pending is not None:
                take_chunk(*pending, facts, index_records)
                pending, index_records = None, []
            if isinstance(rec, Chunk):
                s.chunks_seen += 1
                facts.chunk_offsets.add(at)
                pending = (at, rec)
            elif isinstance(rec, Schema):
                s.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                s.channels[rec.id] = rec
            elif isinstance(rec, Attachment):
                s.attachments.append(rec)
            elif isinstance(rec, Metadata):
                s.metadata[rec.name] = dict(rec.metadata)
                facts.metadata_records += 1
            elif isinstance(rec, ChunkIndex):
                facts.chunk_indexes.append(rec)
            elif isinstance(rec, Statistics):
                facts.statistics = rec
            elif isinstance(rec, DataEnd):
                s.data_end = True
            elif isinstance(rec, Footer):
                s.footer = rec
                s.footer_at = s.bytes_total - 37
            if n is None:
                b = RecordBuilder()
                rec.write(b)
                n = len(b.end())
            at += n
        if pending is not None:
            take_chunk(*pending, facts, index_records)
    for cid in seqs:
        s.add_messages(cid, np.array(seqs[cid], dtype=np.uint32), np.array(times[cid], dtype=np.uint64))
    s.finish()
    return s


def bench_verify(quick: bool = False, rows=None) -> dict:
    from bench.longlog import RECORD_S, record_moving, write_long_log

    sizes = QUICK_MB if quick else FULL_MB
    rows = rows if rows is not None else record_moving(int(round(RECORD_S * 1000)))
    out = {"verify_sizes_mb": list(sizes), "verify_repeats": REPEATS}
    per_mb = {}
    with tempfile.TemporaryDirectory(prefix="twin-verify-bench-") as tmp:
        for mb in sizes:
            info = write_long_log(Path(tmp), f"verify-{mb}mb", mb=mb, rows=rows)
            path, size_mb = info["path"], info["bytes"] / 1e6
            runs = [_child(_VERIFY_CHILD, str(path)) for _ in range(REPEATS)]
            if not all(r["ok"] for r in runs):
                raise RuntimeError(f"verify of the {mb} MB bench log failed")
            cpu = [r["cpu_s"] for r in runs]
            wall = [r["wall_s"] for r in runs]
            key = f"verify_{mb}mb"
            out[f"{key}_file_mb"] = size_mb
            out[f"{key}_sim_s"] = info["sim_s"]
            out[f"{key}_mb_per_s"] = size_mb / min(cpu)
            out[f"{key}_mb_per_s_cpu_range"] = [size_mb / max(cpu), size_mb / min(cpu)]
            out[f"{key}_mb_per_s_wall_range"] = [size_mb / max(wall), size_mb / min(wall)]
            out[f"{key}_peak_rss_mb"] = max(r["peak_rss_mb"] for r in runs)
            per_mb[mb] = min(cpu) / size_mb
            if mb == sizes[0]:
                base = [_child(_MCAP_CHILD, str(path), str(ROOT)) for _ in range(2)]
                if [b["checks"] for b in base] != [runs[0]["checks"]] * 2 or not all(b["ok"] for b in base):
                    raise RuntimeError("mcap's reader and ours disagree on the bench log")
                out["verify_mcap_reader_mb_per_s"] = size_mb / min(b["cpu_s"] for b in base)
                out["verify_vs_mcap_reader_speedup"] = min(b["cpu_s"] for b in base) / min(cpu)
            path.unlink()
    target = 200 if 200 in sizes else sizes[-1]
    out["verify_mb_per_s"] = out[f"verify_{target}mb_mb_per_s"]
    out["verify_target_log_mb"] = target
    out["verify_cost_growth_ratio"] = per_mb[sizes[-1]] / per_mb[sizes[0]]
    return out


def _run_trajectory(sim_s: float, out: Path) -> dict:
    """``twin run`` of the replay bench's trajectory of ``sim_s`` simulated seconds: the log and the run's CPU
    time (the child's user + system) and wall time."""
    from bench.replay_bench import trajectory_toml

    scen = out / f"traj_{int(sim_s)}.toml"
    scen.write_text(trajectory_toml(sim_s))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "run", str(scen), "--out", str(out / "runs"), "--json"],
                          capture_output=True, text=True, env=_env(), cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"trajectory run of {sim_s} s failed: {proc.stderr[-2000:]}")
    run_dir = Path(json.loads(proc.stdout)["run_dir"])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"log": next(run_dir.glob("*.mcap")), "run_cpu_s": cpu, "run_wall_s": wall}


def _cli_cpu(*args: str) -> float:
    """CPU time (user + system) of ``python3 -m twin.cli ARGS`` in a fresh process: what a user's command costs,
    imports included."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, env=_env(),
                          cwd=ROOT)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"twin {' '.join(args)} failed: {proc.stderr[-2000:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def audit_costs(log: Path, run_cpu_s: float | None = None) -> dict:
    """The audit's costs on ``log`` (a finished run's log), in a fresh process: see the module docstring."""
    r = _child(_AUDIT_CHILD, str(log))
    cli_verify = _cli_cpu("verify", str(log))
    cli_audit = _cli_cpu("audit", str(log), "--no-resimulate")
    if not all(v["ok"] for v in r.values()):
        raise RuntimeError(f"the audit of {log} is not OK: {r}")
    manifest = json.loads(log.with_name(log.stem + ".manifest.json").read_text())
    steps = int(manifest["steps"])
    mb = log.stat().st_size / 1e6
    resim = r["audit"]["cpu_s"] - r["audit_no_resim"]["cpu_s"]
    rest = r["audit_no_resim"]["cpu_s"] - r["verify"]["cpu_s"]
    rest_first = r["audit_no_resim_first"]["cpu_s"] - r["verify_first"]["cpu_s"]
    out = {"sim_s": steps * 1e-3, "mcap_mb": mb, "verify_cpu_s": r["verify"]["cpu_s"],
           "audit_cpu_s": r["audit"]["cpu_s"], "audit_no_resim_cpu_s": r["audit_no_resim"]["cpu_s"],
           "audit_wall_s": r["audit"]["wall_s"], "resim_cpu_s": resim, "rest_cpu_s": rest,
           "run_manifest_wall_s": manifest["wall_clock_s"],
           "audit_cpu_s_per_sim_s": r["audit"]["cpu_s"] / (steps * 1e-3), "audit_cpu_s_per_mb": r["audit"]["cpu_s"] / mb,
           "rest_over_verify": rest / r["verify"]["cpu_s"],
           "first_rest_over_verify": rest_first / r["verify_first"]["cpu_s"],
           "cli_verify_cpu_s": cli_verify, "cli_audit_no_resim_cpu_s": cli_audit,
           "cli_rest_over_verify": (cli_audit - cli_verify) / cli_verify,
           "resim_over_run_wall": resim / manifest["wall_clock_s"]}
    if run_cpu_s is not None:
        out["run_cpu_s"] = run_cpu_s
        out["resim_over_run_cpu"] = resim / run_cpu_s
    return out


def bench_audit(quick: bool = False, campaign_log: Path | None = None, campaign_cpu_s: float | None = None) -> dict:
    sims = (20.0,) if quick else (20.0, 200.0)
    out = {}
    with tempfile.TemporaryDirectory(prefix="twin-audit-bench-") as tmp:
        for s in sims:
            run = _run_trajectory(s, Path(tmp))
            for k, v in audit_costs(run["log"], run["run_cpu_s"]).items():
                out[f"audit_traj{int(s)}s_{k}"] = v
    if campaign_log is not None and Path(campaign_log).exists():
        for k, v in audit_costs(Path(campaign_log), campaign_cpu_s).items():
            out[f"audit_campaign_{k}"] = v
    keys = [k[:-len("_audit_cpu_s")] for k in out if k.endswith("_audit_cpu_s") and not k.endswith("_no_resim_audit_cpu_s")]
    longest = max(keys, key=lambda k: out[f"{k}_mcap_mb"])
    out["audit_longest_log"] = longest[len("audit_"):]
    out["audit_rest_over_verify"] = out[f"{longest}_rest_over_verify"]
    resim = [out[f"{k}_resim_over_run_cpu"] for k in keys if f"{k}_resim_over_run_cpu" in out]
    out["audit_resim_over_run"] = max(resim)
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    quick = "--quick" in argv
    res = {}
    if "--audit-only" not in argv:
        res.update(bench_verify(quick))
    if "--verify-only" not in argv:
        res.update(bench_audit(quick))
    print(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
