"""The wheel works anywhere (issue 21): built from the checkout's files, installed into a fresh venv outside the
repository, run from an empty folder there. ``twin fmu build`` and a reduced campaign must work and give the same
bytes as the same interpreter running the checkout; outputs land under the current folder, never beside the
installed package.

The venv sees the site folders of the interpreter that runs the suite (``tests/venvs.py``: a ``.pth`` file, not
``--system-site-packages``, which would give the base interpreter's, without the lock when the suite runs in a
venv), and the wheel is installed with ``--no-deps``, so the test needs no download of the dependencies; it
asserts that ``twin`` itself is imported from the venv's own site-packages, not from the checkout or its editable
install. The FMUs are compared with a build by the *venv's*
interpreter from the checkout, because each FMU records the interpreter that built it
(``resources/hltst_python.txt``, the loader's second choice) and its GUID is derived from every file; a build by
another interpreter differs in exactly that file and the GUID (checked too).
"""
import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT, SESSION_CACHE
from venvs import clean_env, make_venv

NAMES = ("SwingTable.fmu", "Compensator.fmu", "HydraulicCylinder.fmu", "HLTST.ssp")
#: A campaign shrunk to a few seconds: one identification step per side, 3 validation runs, no load, two
#: controllers.
SMALL = ("--set", "experiment.step_deg=2.5", "--set", "experiment.max_deg=2.5", "--set", "experiment.runs=3",
         "--set", 'experiment.controllers=["linear","compensated"]', "--set", "experiment.payloads_kg=[0.0]")
#: The campaign's result files that must be byte-identical between the wheel and the checkout.
SAME_RESULTS = ("report.json", "report.md", "validation.csv", "identification.csv", "scenario.json")


def _venv_or_skip():
    try:
        import venv  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"no venv here ({exc}): cannot make a fresh virtual environment")


_env = clean_env  # the environment of a user's shell: no PYTHONPATH pointing into the checkout


def _run(cmd, cwd, env=None, timeout=240):
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env or _env(), capture_output=True, text=True,
                          timeout=timeout)


def _ok(proc):
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-2000:], proc.stderr[-4000:])
    return proc


def _shipped_files() -> set[str]:
    """Every file of the package in the checkout (what twin may read at run time), as wheel paths."""
    return {p.relative_to(ROOT).as_posix() for p in (ROOT / "twin").rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}


def _build_wheel(tmp: Path) -> Path:
    """Build the wheel from a copy of the checkout's files (setuptools writes build/ and egg-info into the
    tree it builds: a stale build/lib could ship removed files, and the checkout stays clean)."""
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "twin", src / "twin", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp / "dist"
    _ok(_run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--disable-pip-version-check", src,
              "-w", dist], cwd=tmp))
    (wheel,) = dist.glob("hltst_twin-*.whl")
    return wheel


def _fmu_entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


@pytest.mark.slow
def test_wheel_installs_and_runs_from_an_empty_folder(tmp_path, fmus):
    _venv_or_skip()
    assert ROOT not in tmp_path.resolve().parents  # everything below happens outside the repository
    wheel = _build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    missing = _shipped_files() - names
    assert not missing, f"the wheel lacks package files: {sorted(missing)}"
    version = re.match(r"hltst_twin-([^-]+)-", wheel.name)[1]

    venv = tmp_path / "venv"
    py, twin = make_venv(venv), venv / "bin" / "twin"
    # this Python's pip installs into the venv (--python): the venv needs no pip of its own
    _ok(_run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--ignore-installed",
              "--no-index", "--disable-pip-version-check", wheel], cwd=tmp_path))

    work = tmp_path / "work"
    work.mkdir()
    where = json.loads(_ok(_run([py, "-c", "import json, sysconfig, twin; print(json.dumps("
                                             "[twin.__file__, sysconfig.get_paths()['purelib']]))"], cwd=work)).stdout)
    site = Path(where[1])
    assert Path(where[0]) == site / "twin" / "__init__.py", where  # the venv's copy, not the checkout's
    assert venv in site.parents and ROOT not in Path(where[0]).parents

    # twin fmu build from the empty folder: into ./build/fmu
    build = _ok(_run([twin, "fmu", "build"], cwd=work))
    assert "Traceback" not in build.stderr
    out = work / "build" / "fmu"
    for name in NAMES:
        with zipfile.ZipFile(out / name) as z:
            assert z.testzip() is None

    # the same interpreter building from the checkout gives the same bytes
    repo = tmp_path / "repo"
    repo.mkdir()
    code = ("import sys, twin; from twin.fmu.build import build_all; build_all(sys.argv[1]); "
            "print(twin.__file__)")
    got = _ok(_run([py, "-c", code, repo / "fmu"], cwd=repo, env=_env(PYTHONPATH=str(ROOT))))
    assert Path(got.stdout.strip()) == ROOT / "twin" / "__init__.py"
    for name in NAMES:
        assert (out / name).read_bytes() == (repo / "fmu" / name).read_bytes(), name
    # another interpreter (this test's, via the session's build): only the recorded interpreter and the GUID
    for name in NAMES[:3]:
        ours, theirs = _fmu_entries(out / name), _fmu_entries(fmus[name[:-4]])
        assert ours.keys() == theirs.keys()
        differ = {k for k in ours if ours[k] != theirs[k]}
        assert differ <= {"resources/hltst_python.txt", "modelDescription.xml"}, (name, differ)
        assert ours["resources/hltst_python.txt"].startswith(f"executable {py}\n".encode())
        blank = re.compile(rb'guid="[^"]*"')
        assert blank.sub(b"", ours["modelDescription.xml"]) == blank.sub(b"", theirs["modelDescription.xml"])

    # a reduced campaign from the empty folder: ./logs/<run-id>/, silent on stderr (no git noise)
    camp = _ok(_run([twin, "campaign", *SMALL, "--json"], cwd=work))
    assert camp.stderr == "", camp.stderr[-2000:]
    res = json.loads(camp.stdout)
    run_dir = work / res["run_dir"]
    assert run_dir.parent == work / "logs" and res["status"] == "ok"
    for f in (*SAME_RESULTS, f"{res['run_id']}.mcap", f"{res['run_id']}.manifest.json"):
        assert (run_dir / f).stat().st_size > 0, f
    from mcap.reader import make_reader

    with open(run_dir / f"{res['run_id']}.mcap", "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attached = {a.name: a.data for a in reader.iter_attachments()}
    assert meta["run"]["git_commit"] == "unknown" and meta["run"]["version.hltst-twin"] == version
    for name in NAMES:
        assert attached[name] == (out / name).read_bytes(), name
    # the campaign built its FMUs into the cache folder (the session's, conftest.py), keyed by the venv's python
    records = set()
    for d in (SESSION_CACHE / "hltst-twin" / "fmu").glob("fmi2-*"):
        with zipfile.ZipFile(d / "SwingTable.fmu") as z:
            if "resources/hltst_python.txt" in z.namelist():
                records.add(z.read("resources/hltst_python.txt").split(b"\n")[0])
    if "resources/hltst_python.txt" in _fmu_entries(out / "SwingTable.fmu"):   # with the native loader (cc)
        assert f"executable {py}".encode() in records, records
    # the same campaign run from the checkout by the same interpreter: the same result files
    ref = json.loads(_ok(_run([py, "-m", "twin.cli", "campaign", *SMALL, "--json", "--no-log"], cwd=repo,
                              env=_env(PYTHONPATH=str(ROOT)))).stdout)
    assert ref["run_id"] == res["run_id"]
    for f in SAME_RESULTS:
        assert (repo / ref["run_dir"] / f).read_bytes() == (run_dir / f).read_bytes(), f

    # what needs a checkout says so (exit 2, no traceback); nothing was written beside the installed package
    bench = _run([twin, "bench", "--quick"], cwd=work)
    assert bench.returncode == 2 and "source checkout" in bench.stderr and "Traceback" not in bench.stderr
    assert not (site / "build").exists() and not (site / "logs").exists()
    assert sorted(p.name for p in work.iterdir()) == ["build", "logs"]


def _lock() -> dict[str, str]:
    from packaging.utils import canonicalize_name

    out = {}
    for n, line in enumerate((ROOT / "requirements" / "lock.txt").read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            m = re.fullmatch(r"([A-Za-z0-9._-]+)==([A-Za-z0-9.+!-]+)", line)
            assert m, f"requirements/lock.txt:{n}: not NAME==VERSION: {line!r}"
            out[canonicalize_name(m[1])] = m[2]
    return out


def test_the_lock_holds_every_dependency_at_a_version_pyproject_allows():
    """Every requirement of pyproject.toml (runtime and test) is locked at a version its range allows, and so,
    transitively, is every requirement of each locked package (read from its installed metadata where the
    installed version is the locked one: all of them after scripts/install.sh, as in CI)."""
    import tomllib
    from importlib import metadata

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    lock = _lock()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [(Requirement(r), "pyproject.toml")
            for r in project["dependencies"] + project["optional-dependencies"]["test"]]
    for name in ("pythonfmu3", "cryptography"):  # runtime dependencies added beside this lock
        assert any(canonicalize_name(r.name) == name for r, _ in todo), name
    seen, walked, other = set(), 0, set()
    while todo:
        req, by = todo.pop()
        key = (canonicalize_name(req.name), frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        name = key[0]
        assert name in lock, f"{req} (required by {by}) is not in requirements/lock.txt: run scripts/lock.sh"
        assert req.specifier.contains(lock[name], prereleases=True), f"{by} wants {req}, the lock has {lock[name]}"
        try:
            if metadata.version(req.name) != lock[name]:
                other.add(name)  # another version installed here: its requirements say nothing of the locked one's
                continue
        except metadata.PackageNotFoundError:
            other.add(name)
            continue
        walked += 1
        for text in metadata.requires(req.name) or []:
            sub = Requirement(text)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in ("", *req.extras)):
                todo.append((sub, f"{req.name} {lock[name]}"))
    assert walked > 0
    if not other:  # the whole tree was walked: nothing in the lock may be left over
        unused = set(lock) - {n for n, _ in seen}
        assert not unused, f"requirements/lock.txt holds packages nothing requires: {sorted(unused)}"


def test_floors_are_pyprojects_lower_bounds():
    """requirements/floors.txt (the oldest set the tests ran with) pins each ``>=`` bound of pyproject.toml."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    bounds = {}
    for text in project["dependencies"] + project["optional-dependencies"]["test"]:
        req = Requirement(text)
        for spec in req.specifier:
            if spec.operator == ">=":
                bounds[canonicalize_name(req.name)] = Version(spec.version)
                if "distributed" in req.extras:  # dask[distributed]: distributed is released with dask
                    bounds["distributed"] = Version(spec.version)
    floors = {}
    for line in (ROOT / "requirements" / "floors.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            floors[canonicalize_name(name)] = Version(version)
    assert floors == bounds
