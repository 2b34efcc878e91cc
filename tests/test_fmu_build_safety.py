"""FMU builds are atomic and serialised (issue 13): concurrent builds into one folder, a full disk, a read-only
folder. Real subprocesses, real file systems (a small tmpfs when root)."""
import os
import subprocess
import sys
import zipfile
from pathlib import Path

from conftest import ROOT, small_tmpfs

NAMES = ("SwingTable.fmu", "Compensator.fmu", "HydraulicCylinder.fmu", "HLTST.ssp")
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def twin(*args):
    return subprocess.Popen([sys.executable, "-m", "twin.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)


def finish(proc):
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def leftovers(folder: Path):
    return [p.name for p in folder.iterdir() if p.name.startswith(".build-")]


def test_two_concurrent_fmu_builds_into_one_folder(fmus, tmp_path):
    out = tmp_path / "fmu"
    results = [finish(p) for p in [twin("fmu", "build", "--out", out), twin("fmu", "build", "--out", out)]]
    for rc, stdout, stderr in results:
        assert rc == 0, stderr[-3000:]
        assert "Traceback" not in stderr
    for name in NAMES:
        with zipfile.ZipFile(out / name) as z:
            assert z.testzip() is None
        key = name.split(".")[0]
        assert (out / name).read_bytes() == fmus[key].read_bytes(), name  # complete and reproducible
    assert leftovers(out) == []


def test_two_first_runs_build_once_and_share_the_build(tmp_path):
    """Two processes that need the FMUs on a fresh checkout: one builds, the other waits and reuses it."""
    build = tmp_path / "build"
    code = ("import os, sys; from twin.runner.session.twin_system import ensure_fmus; p = ensure_fmus(sys.argv[1]); "
            "print(*[os.stat(p[k]).st_ino for k in sorted(p)])")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(build)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=ENV) for _ in range(2)]
    results = [finish(p) for p in procs]
    for rc, _, stderr in results:
        assert rc == 0, stderr[-3000:]
    assert results[0][1] == results[1][1]  # the same files (inodes): the waiter did not rebuild
    assert (build / ".source-hash").exists() and leftovers(build) == []
    for name in NAMES:
        with zipfile.ZipFile(build / name) as z:
            assert z.testzip() is None


def test_fmu_build_on_a_full_disk_is_one_message_and_nothing_half_written(tmp_path):
    with small_tmpfs(tmp_path / "small", "600k") as small:
        out = small / "fmu"
        rc, _, err = finish(twin("fmu", "build", "--out", out))
        assert rc == 1, err[-3000:]
        assert "Traceback" not in err
        assert f"twin: error: no space left on device while writing {out}/" in err
        assert sorted(p.name for p in out.iterdir()) == [".build.lock"]  # no FMU, no temporary folder


def test_fmu_build_into_a_read_only_folder_is_one_message_and_changes_nothing(fmus, tmp_path):
    with small_tmpfs(tmp_path / "ro", "8m") as ro:
        out = ro / "fmu"
        rc, _, err = finish(twin("fmu", "build", "--out", out))
        assert rc == 0, err
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        for target in (out, ro / "new"):
            rc, _, err = finish(twin("fmu", "build", "--out", target))
            assert rc == 1 and "Traceback" not in err, err[-3000:]
            assert f"twin: error: cannot write {target}" in err and ": read-only file system" in err
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
