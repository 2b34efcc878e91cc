"""The FMUs that runs build on demand go to the user's cache folder (issue 30), ``$XDG_CACHE_HOME/hltst-twin``:
keyed by what they depend on, shared by concurrent processes, never reused when stale, pruned when old and
unused; a read-only cache with a build works, an unwritable or full one is one sentence naming it.

Real processes and real file systems (a small tmpfs, remounted read-only, when root). About 20 s: three FMU
builds (a fresh cache, changed sources, a full disk).
"""
import fcntl
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT, SESSION_CACHE, small_tmpfs

NAMES = ("SwingTable.fmu", "Compensator.fmu", "HydraulicCylinder.fmu", "HLTST.ssp")
#: prints the build folder and the inodes of its files (the same inodes: the same build, not a rebuild)
ENSURE = ("import os, sys; from twin.runner.session.twin_system import ensure_fmus; p = ensure_fmus(); "
          "print(p['HLTST'].parent, *[os.stat(p[k]).st_ino for k in sorted(p)]); sys.stdout.flush(); "
          "sys.stdin.read() if len(sys.argv) > 1 else None")


def _env(cache, pythonpath=ROOT, **extra):
    return {**os.environ, "PYTHONPATH": str(pythonpath), "XDG_CACHE_HOME": str(cache), **extra}


def _twin(*args, cwd, cache):
    return subprocess.run([sys.executable, "-m", "twin.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=_env(cache), timeout=300)


@pytest.fixture(scope="module")
def record(signed_campaign, tmp_path_factory):
    """A real table's record (CSV) for `twin shadow`: a short campaign's log exported at 100 Hz."""
    out = tmp_path_factory.mktemp("record") / "record.csv"
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "shadow", "--export-record", signed_campaign[0], out,
                           "--rate", "100"], capture_output=True, text=True, cwd=out.parent,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_two_first_runs_build_once_into_the_cache_and_write_nothing_where_they_run(tmp_path):
    cache, work = tmp_path / "cache", tmp_path / "work"
    work.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", ENSURE], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=work, env=_env(cache)) for _ in range(2)]
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    for out, err, rc in results:
        assert rc == 0, err[-3000:]
    assert results[0][0] == results[1][0]   # one build, the same files
    folder = Path(results[0][0].split()[0])
    assert folder.parent == cache / "hltst-twin" / "fmu" and folder.name.startswith("fmi2-")
    assert sorted(p.name for p in folder.iterdir()) == sorted([".build.lock", ".source-hash", *NAMES])
    for name in NAMES:
        with zipfile.ZipFile(folder / name) as z:
            assert z.testzip() is None
    assert list(work.iterdir()) == []


def _aged(folder: Path, days: float) -> None:
    t = time.time() - days * 86400
    os.utime(folder / ".source-hash", (t, t))


def test_changed_sources_get_their_own_build_and_old_unused_builds_are_removed(tmp_path):
    """A copy of the package with one slave changed: a new folder with other FMU bytes (the stale build is not
    reused); after that build, the builds unused for more than a day go, except the one a process still holds."""
    from twin.runner.session.fmu_cache import PRUNE_AFTER_S, prune

    cache = tmp_path / "cache"
    holder = subprocess.Popen([sys.executable, "-c", ENSURE, "hold"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=_env(cache))
    try:
        old = Path(holder.stdout.readline().split()[0])   # built, and held until its stdin closes
        fmu = cache / "hltst-twin" / "fmu"
        forgotten = fmu / "fmi2-0123456789abcdef"          # a build of long-gone sources nobody uses
        shutil.copytree(old, forgotten)
        _aged(old, 2)
        _aged(forgotten, 2)
        src = tmp_path / "src"
        shutil.copytree(ROOT / "twin", src / "twin", ignore=shutil.ignore_patterns("__pycache__"))
        slave = src / "twin" / "fmu" / "slaves" / "swing_table_slave.py"
        slave.write_text(slave.read_text() + "\n# changed\n")
        proc = subprocess.run([sys.executable, "-c", ENSURE], capture_output=True, text=True, cwd=tmp_path,
                              env=_env(cache, src), timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        new = Path(proc.stdout.split()[0])
        assert new != old and new.parent == fmu
        assert (new / "SwingTable.fmu").read_bytes() != (old / "SwingTable.fmu").read_bytes()
        assert (new / "Compensator.fmu").read_bytes() == (old / "Compensator.fmu").read_bytes()
        assert sorted(p.name for p in fmu.iterdir()) == sorted([old.name, new.name])   # forgotten removed
        fd = os.open(old / ".build.lock", os.O_RDONLY)   # the holder's lock is shared: users go on, pruners not
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    assert prune(fmu, keep=new) == [old.name]   # no longer held
    assert prune(fmu, keep=new, now=time.time() + PRUNE_AFTER_S - 60) == []   # the new one is recent
    assert sorted(p.name for p in fmu.iterdir()) == [new.name]


def test_a_read_only_cache_with_a_build_works_and_without_one_says_how_to_choose_another(record, tmp_path):
    from twin.runner.session.fmu_cache import build_folder, ensure_fmus

    built = ensure_fmus()["HLTST"].parent   # the session's build (the same interpreter and sources)
    work = tmp_path / "work"
    work.mkdir()
    with small_tmpfs(tmp_path / "ro", "8m") as ro:
        shutil.copytree(SESSION_CACHE / "hltst-twin" / "fmu" / built.name, ro / "hltst-twin" / "fmu" / built.name)
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        proc = _twin("shadow", record, "--no-log", cwd=work, cache=ro)
        assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
        proc = _twin("shadow", record, "--no-log", cwd=work, cache=ro / "empty")
        assert proc.returncode == 1, proc.stderr[-3000:]
        root = ro / "empty" / "hltst-twin"
        assert proc.stderr == (f"twin: error: cannot write the FMU build into the cache folder {root} ({ro}/empty: "
                               f"read-only file system); free space there or choose another cache folder with "
                               f"XDG_CACHE_HOME=/some/folder (twin caches into $XDG_CACHE_HOME/hltst-twin)\n")
    assert list(work.iterdir()) == []
    assert build_folder().name == built.name


def test_a_full_cache_says_so_and_leaves_no_partial_build(record, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    with small_tmpfs(tmp_path / "small", "600k") as small:
        proc = _twin("shadow", record, "--no-log", cwd=work, cache=small)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
        root = small / "hltst-twin"
        assert proc.stderr.startswith(f"twin: error: cannot write the FMU build into the cache folder {root} "
                                      f"({root}/fmu/fmi2-")
        assert ": no space left on device); free space there or choose another cache folder with XDG_CACHE_HOME" \
            in proc.stderr
        (folder,) = (root / "fmu").iterdir()
        assert sorted(p.name for p in folder.iterdir()) == [".build.lock"]   # no FMU, no temporary, no stamp
    assert list(work.iterdir()) == []


def test_the_cache_folder_follows_xdg_and_ignores_a_relative_one(tmp_path, monkeypatch):
    """XDG base directory rules: $XDG_CACHE_HOME/hltst-twin when absolute, else ~/.cache/hltst-twin (a relative
    XDG_CACHE_HOME would put the cache in whatever folder twin starts in)."""
    from twin.runner.session.cache import cache_root

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "hltst-twin"
    for value in ("relative/cache", ""):
        monkeypatch.setenv("XDG_CACHE_HOME", value)
        assert cache_root() == tmp_path / "home" / ".cache" / "hltst-twin"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_root() == tmp_path / "home" / ".cache" / "hltst-twin"
    monkeypatch.setenv("HOME", "")   # no usable HOME: the user's home folder from the password database
    import pwd

    assert cache_root() == Path(pwd.getpwuid(os.getuid()).pw_dir) / ".cache" / "hltst-twin"


# -- the compiled loaders ------------------------------------------------------------------------------------
def _counting_compiles(monkeypatch):
    """Count the compiler runs of ``twin.fmu.native`` (the real compiler still runs)."""
    import twin.fmu.native as native

    runs = []
    real = native.subprocess.run

    def run(cmd, *a, **kw):
        runs.append(cmd[0])
        return real(cmd, *a, **kw)

    monkeypatch.setattr(native.subprocess, "run", run)
    return native, runs


def test_a_compiled_loader_is_kept_in_the_cache_and_checked_when_read(tmp_path, monkeypatch):
    """The second compile of the same loader takes the cache's bytes (no compiler run), which are the compiler's
    bytes; a damaged entry is compiled again; another variant (the FMI 3.0 loader) has its own entry; a loader
    cache that cannot be written changes nothing but the speed."""
    native, runs = _counting_compiles(monkeypatch)
    if native.compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    first, note = native.compile_loader()
    assert first and len(runs) == 1
    (entry,) = (tmp_path / "xdg" / "hltst-twin" / "loader").glob("linux64-*.bin")
    assert entry.read_bytes() == first and not [p for p in entry.parent.iterdir() if p.name.startswith(".")]
    again, note_again = native.compile_loader()
    assert again == first and note_again == note and len(runs) == 1          # from the cache
    entry.write_bytes(first[:-1] + bytes([first[-1] ^ 1]))                  # a damaged entry: compiled again
    assert native.compile_loader()[0] == first and len(runs) == 2
    fmi3, _ = native.compile_loader(source="fmu_loader3.c", include="fmi3", label="x86_64-linux",
                                    pythonfmu="pythonfmu3")
    assert fmi3 != first and len(runs) == 3 and len(list(entry.parent.glob("x86_64-linux-*.bin"))) == 1
    # a cache folder that cannot be written (a file where its folder would be): compiled, the same bytes
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "blocked"))
    (tmp_path / "blocked").mkdir()
    (tmp_path / "blocked" / "hltst-twin").write_text("not a folder")
    assert native.compile_loader()[0] == first and len(runs) == 4
    assert native.compile_loader()[0] == first and len(runs) == 5
    # the cache has no say in a failed compile: the error names the compiler's message
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    with pytest.raises(RuntimeError, match="compiling the linux64 FMU loader failed"):
        native.compile_loader(source="no_such_loader.c")
