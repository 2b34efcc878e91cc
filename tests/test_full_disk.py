"""Full disks and write errors, one test per writer family (issue 30; docs/reliability.md, "Full disks and write
errors"): the real `twin` command writes onto a real small tmpfs, mounted in a private mount namespace
(`unshare -rm`: no root needed, and the mount ends with the command), with a time bound. Each must exit 1 within
BOUND_S with one sentence naming the file, and leave no file under the final name and no temporary file.

Elsewhere: the run's own MCAP log (written in place, kept for `--recover`) in tests/test_stops.py, the FMU build's
zip (a child process) in tests/test_fmu_build_safety.py. An EIO is not produced here: this machine has no
device-mapper (dm-error) and no FUSE server, and a loop device shrunk under a mounted ext4 gives a real EIO only
after fsync has hung in the kernel's writeback until the device is restored; RLIMIT_FSIZE's EFBIG is the real
error other than ENOSPC that the tests use.
"""
import functools
import os
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import ROOT, run_twin

BOUND_S = 30.0
#: mount a tmpfs of size $1 on $2, fill it when $3 is 1, run the rest under `timeout`, list what is left in $4
_SCRIPT = ('mount -t tmpfs -o size="$1" tmpfs "$2" || exit 97\n'
           'if [ "$3" = 1 ]; then cat /dev/zero > "$2/filler" 2>/dev/null; fi\n'
           'listing="$4"; dir="$2"; shift 4\n'
           f'timeout -k 5 {BOUND_S:g} "$@"; rc=$?\n'
           'find "$dir" -mindepth 1 -printf "%y %P\\n" > "$listing"\n'
           'exit $rc\n')


@functools.lru_cache(maxsize=1)
def _namespace() -> tuple[list[str] | None, str]:
    """The command prefix that gives a private mount namespace where tmpfs can be mounted (and why none does)."""
    if shutil.which("unshare") is None:
        return None, "no unshare (util-linux) on PATH"
    why = ""
    probe = Path(os.environ.get("TMPDIR", "/tmp")) / f"twin-ns-probe-{os.getpid()}"
    probe.mkdir(exist_ok=True)
    try:
        for prefix in (["unshare", "-rm"], ["unshare", "-m"]):
            p = subprocess.run([*prefix, "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$1"', "sh", str(probe)],
                               capture_output=True, text=True)
            if p.returncode == 0:
                return prefix, ""
            why = p.stderr.strip()
    finally:
        probe.rmdir()
    return None, f"cannot mount a tmpfs in a private mount namespace here: {why}"


@dataclass
class Outcome:
    rc: int
    seconds: float
    err: str
    files: list[str]      # regular files and symlinks left on the tmpfs (the filler aside)


def on_tmpfs(tmp_path: Path, size: str | int, args, fill: bool = False, env: dict | None = None,
             preexec=None) -> tuple[Path, Outcome]:
    """Run `twin ARGS` ({D} standing for the tmpfs folder) with a tmpfs of ``size`` (bytes or "2m") there,
    filled first when ``fill``."""
    prefix, why = _namespace()
    if prefix is None:
        pytest.skip(why)
    d = tmp_path / "disk"
    d.mkdir()
    listing = tmp_path / "listing.txt"
    args = [str(a).replace("{D}", str(d)) for a in args]
    t0 = time.monotonic()
    proc = subprocess.run([*prefix, "sh", "-c", _SCRIPT, "sh", str(size), str(d), "1" if fill else "0", str(listing),
                           sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}, preexec_fn=preexec)
    seconds = time.monotonic() - t0
    assert proc.returncode != 97, proc.stderr
    left = [line.split(" ", 1) for line in listing.read_text().splitlines()]
    files = sorted(name for kind, name in left if kind != "d" and name != "filler")
    return d, Outcome(proc.returncode, seconds, proc.stderr, files)


def assert_one_sentence(o: Outcome, sentence: str) -> None:
    """Exit 1 within the bound, stderr exactly ``twin: error: SENTENCE``, nothing left on the disk."""
    assert o.rc == 1, (o.rc, o.err[-3000:])   # 124: the time bound was hit
    assert o.seconds < BOUND_S
    assert [line for line in o.err.splitlines() if line.strip()] == [f"twin: error: {sentence}"], o.err[-3000:]
    assert o.files == [], o.files


@pytest.fixture(scope="module")
def small_log(signed_campaign):
    return signed_campaign[0]


def test_documents_held_in_memory(tmp_path):
    """JSON, Markdown, CSV (write_atomic): `twin commands --csv` onto a full disk."""
    d, o = on_tmpfs(tmp_path, "1m", ["commands", "--pitch", "2", "--roll", "-1", "--csv", "{D}/out/set.csv"],
                    fill=True)
    assert_one_sentence(o, f"no space left on device while writing {d}/out/set.csv")


def test_figures_rendered_in_memory(tmp_path):
    """matplotlib's PNGs (rendered into memory, then write_atomic): `twin analyze` writes a heat map first."""
    d, o = on_tmpfs(tmp_path, "1m", ["analyze", "--out", "{D}/an", "--stroke-step", "5", "--mc-tables", "10"],
                    fill=True)
    assert o.err.startswith(f"twin: error: no space left on device while writing {d}/an/heatmap_"), o.err
    assert_one_sentence(o, o.err.strip().removeprefix("twin: error: "))
    assert o.err.strip().endswith(".png")


def test_a_key_pair_whole_or_not_at_all(tmp_path):
    """Exclusive files with their mode (keygen): nothing left, not even the folder it made."""
    d, o = on_tmpfs(tmp_path, "1m", ["keygen", "{D}/keys"], fill=True)
    assert_one_sentence(o, f"no space left on device while writing {d}/keys/twin-signing.key")


def test_a_streamed_log_filling_the_disk(tmp_path, small_log):
    """A file streamed piece by piece (AtomicFile): `verify --recover` onto a disk smaller than the log."""
    assert small_log.stat().st_size > 2 * 1024 * 1024
    d, o = on_tmpfs(tmp_path, "1m", ["verify", small_log, "--recover", "{D}/rec.mcap"])
    assert_one_sentence(o, f"no space left on device while writing {d}/rec.mcap")


def test_a_library_writing_to_a_temporary_name(tmp_path, small_log):
    """A library that opens the file by name (atomic_path: the MCAP logger of `twin shadow --out`)."""
    from twin.runner.field.shadow import record_from_log, write_record

    record = write_record(tmp_path / "record.csv", record_from_log(small_log, rate_hz=20.0))
    d, o = on_tmpfs(tmp_path, "1m", ["shadow", record, "--out", "{D}/sh"], fill=True)
    assert_one_sentence(o, f"no space left on device while writing {d}/sh/shadow.mcap")


@pytest.fixture(scope="module")
def rrd_bytes(small_log, tmp_path_factory):
    """The size of the small campaign's recording, replayed onto an ordinary disk."""
    out = tmp_path_factory.mktemp("rrd") / "ref.rrd"
    run_twin("replay", small_log, "--save", out, check_code=0)
    return out.stat().st_size


@pytest.mark.parametrize("where", ["half-way", "at the footer"])
def test_a_rerun_recording_filling_the_disk(tmp_path, small_log, rrd_bytes, where):
    """Rerun's .rrd (RrdFile: Rerun's file sink into a pipe twin drains): a disk that fills half-way, and one that
    fills in the last few percent, where Rerun flushes its last batch and writes its footer (before: a hang in
    flush, or exit 0 with a truncated .rrd). The recording's size varies from replay to replay (Rerun batches on
    a clock): a margin of 16 KiB let one replay in five fit on the disk under load, so the margin is 3 % (at least
    16 KiB)."""
    size = rrd_bytes // 2 if where == "half-way" else rrd_bytes - max(16 * 1024, rrd_bytes // 32)
    d, o = on_tmpfs(tmp_path, size // 4096 * 4096, ["replay", small_log, "--save", "{D}/r.rrd"])
    assert_one_sentence(o, f"no space left on device while writing {d}/r.rrd")


def test_a_sweep_with_its_dask_space_on_a_full_disk(tmp_path):
    """Dask's worker space (its ``temporary-directory``) and the sweep's own files on one full disk (10-20 s: a
    local Dask cluster starts). Dask's two lock files are its own, left by every sweep."""
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(f'name = "tiny"\nbase = "{ROOT / "scenarios" / "campaign.toml"}"\nsamples = 1\nseed = 3\n'
                     '[[classes]]\nname = "ok"\ntolerance_mm = 0.03\n')
    d, o = on_tmpfs(tmp_path, "1m", ["sweep", sweep, "--workers", "1", "--out", "{D}/sw"], fill=True,
                    env={"DASK_TEMPORARY_DIRECTORY": str(tmp_path / "disk")})
    assert "dask-scratch-space/global.lock" in o.files   # the workers' space was on the full disk
    o.files = [f for f in o.files if f not in ("dask-scratch-space/global.lock", "dask-scratch-space/purge.lock")]
    assert_one_sentence(o, f"no space left on device while writing {d}/sw/tiny/sweep.json")


def test_standard_output_on_a_full_device():
    """Standard output onto /dev/full (a real device that answers every write with ENOSPC)."""
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "twin.cli", "design", "--runs", "13", "--json"], stdout=full,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                              timeout=BOUND_S)
    assert proc.returncode == 1
    assert proc.stderr == "twin: error: no space left on device while writing standard output\n"


def _file_size_limit(n_bytes: int):
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))
    return limit


@pytest.mark.parametrize("args, target", [
    (["replay", "{log}", "--save", "{D}/r.rrd"], "{D}/r.rrd"),
    (["verify", "{log}", "--recover", "{D}/rec.mcap"], "{D}/rec.mcap"),
], ids=["rrd", "mcap"])
def test_a_write_error_other_than_a_full_disk(tmp_path, small_log, args, target):
    """EFBIG from RLIMIT_FSIZE (a real kernel error on every write past 256 KiB), for the Rerun recording and a
    streamed MCAP file: the same kind of sentence, nothing left."""
    args = [a.replace("{log}", str(small_log)) for a in args]
    d, o = on_tmpfs(tmp_path, "64m", args, preexec=_file_size_limit(256 * 1024))
    assert_one_sentence(o, f"cannot write {target.replace('{D}', str(d))}: File too large")


def test_the_pipe_is_a_fifo_where_there_is_no_proc(tmp_path, small_log, monkeypatch):
    """Without /proc/self/fd (not Linux) Rerun's sink writes into a FIFO in a private temporary folder: the same
    recording, and the FIFO's folder is gone once Rerun has opened it."""
    import tempfile

    import twin.log.rerun.rrd_file as rrd_file
    from twin.runner.logtools.replay_scene import replay

    if shutil.which("rerun") is None:
        pytest.skip("no rerun binary on PATH to verify the recording")
    monkeypatch.setattr(rrd_file, "PROC_FD", str(tmp_path / "no-proc"))
    made, mkfifo = [], os.mkfifo
    monkeypatch.setattr(os, "mkfifo", lambda path, mode: (made.append(path), mkfifo(path, mode))[1])
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "fifo.rrd"
    replay(small_log, out)
    assert len(made) == 1 and made[0].startswith(str(tmp_path / "tmp"))
    assert list((tmp_path / "tmp").iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == \
        ["fifo.rrd", "tmp"]
    proc = subprocess.run(["rerun", "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_write_fsyncs_the_file_then_its_folder_after_the_rename(tmp_path, monkeypatch):
    """The rename is made durable too: after the file's fsync and its rename, the folder itself is fsynced
    (``atomic.sync_folder``), for a replaced file and for an exclusive one alike."""
    import stat

    from twin.log import atomic

    calls = []
    real_fsync = os.fsync

    def fsync(fd):
        mode = os.fstat(fd).st_mode
        calls.append(("folder" if stat.S_ISDIR(mode) else "file", (tmp_path / "out.json").exists()))
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    atomic.write_atomic(tmp_path / "out.json", "{}")
    assert calls == [("file", False), ("folder", True)]   # the file before the rename, the folder after it
    calls.clear()
    atomic.write_atomic(tmp_path / "key.pem", b"k", exclusive=True, mode=0o600)
    assert [kind for kind, _ in calls] == ["file", "folder"]


def test_finished_files_are_moved_into_place_durably(tmp_path, monkeypatch):
    """``atomic.move_durably`` (the FMU build's last step, out of its temporary folder): every file fsynced before
    any rename, then renamed, then each destination folder fsynced once."""
    import stat

    from twin.log import atomic

    src, out = tmp_path / "build", tmp_path / "out"
    src.mkdir()
    out.mkdir()
    names = ("A.fmu", "B.fmu", "HLTST.ssp")
    for name in names:
        (src / name).write_bytes(name.encode())
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        st = os.fstat(fd)
        events.append(("fsync", "folder" if stat.S_ISDIR(st.st_mode) else "file"))
        return real_fsync(fd)

    def replace(a, b):
        events.append(("rename", Path(b).name))
        return real_replace(a, b)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    atomic.move_durably([(src / n, out / n) for n in names])
    assert events == [("fsync", "file")] * 3 + [("rename", n) for n in names] + [("fsync", "folder")]
    assert sorted(p.name for p in out.iterdir()) == sorted(names) and not list(src.iterdir())
    assert (out / "B.fmu").read_bytes() == b"B.fmu"
