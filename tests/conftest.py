import fcntl
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"

#: One cache folder per test session, for this process and every process it starts (XDG_CACHE_HOME): the FMUs
#: that runs build on demand are built once per session (about 3 s, FMI 3.0 another 3 s when a test needs them),
#: and the suite writes nothing into ~/.cache or the checkout (Hypothesis' example database goes here too, not
#: into ./.hypothesis). Removed when the session ends. Under pytest-xdist the main process makes it and its
#: workers (started from it, so they inherit HLTST_TEST_SESSION_CACHE) use the same folder: one build of each
#: FMU per session, whichever worker needs it first (twin's cache builds under a lock; the others wait).
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if _WORKER and os.environ.get("HLTST_TEST_SESSION_CACHE"):
    SESSION_CACHE = Path(os.environ["HLTST_TEST_SESSION_CACHE"])
else:
    SESSION_CACHE = Path(tempfile.mkdtemp(prefix="hltst-test-cache-"))
    os.environ["HLTST_TEST_SESSION_CACHE"] = str(SESSION_CACHE)
os.environ["XDG_CACHE_HOME"] = str(SESSION_CACHE)
os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = str(SESSION_CACHE / "hypothesis")
#: Compiled bytecode for every Python process the suite starts (its workers, ~350 `twin` processes, the build
#: processes) goes to the session cache too (PYTHONPYCACHEPREFIX), never beside the sources: each process then
#: imports twin and the tests from bytecode instead of compiling them again (~0.15 s of CPU per process where
#: PYTHONDONTWRITEBYTECODE is set, as on these machines; it is lifted for the suite's processes only).
os.environ["PYTHONPYCACHEPREFIX"] = str(SESSION_CACHE / "pycache")
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)


def _seed_pycache(prefix: Path) -> None:
    """Give the session's bytecode folder the bytecode that the interpreter's own folders already hold (the
    standard library's and site-packages' ``__pycache__``, written when they were installed), hard-linked (or
    copied) to where ``PYTHONPYCACHEPREFIX`` makes Python look for it: with a prefix, Python reads no
    ``__pycache__`` beside a source, so numpy, scipy, asyncua, Dask, Rerun, … would otherwise be compiled again in
    every session — in each of the workers that start at once, ~3 s of CPU each. The files are the installed
    ones, checked by Python against their sources' size and time as usual. About 1 s of CPU for ~20 000 files."""
    import sysconfig

    tag = f".{sys.implementation.cache_tag}.pyc"
    for root in {sysconfig.get_paths()[key] for key in ("stdlib", "purelib", "platlib")}:
        for cache in Path(root).rglob("__pycache__"):
            dest = prefix / cache.parent.relative_to(cache.anchor)
            for pyc in cache.iterdir():
                if not pyc.name.endswith(tag):
                    continue
                dest.mkdir(parents=True, exist_ok=True)
                try:
                    os.link(pyc, dest / pyc.name)
                except FileExistsError:
                    pass
                except OSError:   # another file system, or links refused
                    shutil.copyfile(pyc, dest / pyc.name)


if not _WORKER:
    _seed_pycache(SESSION_CACHE / "pycache")
#: One OpenBLAS thread per process: the workers already fill the cores (more BLAS threads only oversubscribe
#: them), twin's matrices are a few rows (least squares, 2×2 … 6×6 covariances), and starting a thread pool costs
#: each process ~0.1 s of CPU at numpy's import. A value the caller set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def pytest_unconfigure(config):
    if not _WORKER:   # the main process, after every worker has ended
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


#: the options of the command line itself (not addopts) that choose how to distribute
_DIST_OPTIONS = ("-n", "--numprocesses", "--dist", "-d", "--tx", "--maxprocesses")


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """The default run (no test paths, or a folder) runs on pytest-xdist workers (pyproject's addopts: ``-n``,
    ``--dist loadgroup``); a run that names test files or test ids (``python3 -m pytest tests/test_x.py``) runs
    in this one process, which starts in a second instead of the workers' few seconds. Distribution options on
    the command line (or in PYTEST_ADDOPTS) win: ``-n 2`` runs one file on two workers, ``-n 0`` the whole suite
    in one process."""
    if not config.pluginmanager.hasplugin("xdist") or not getattr(config.option, "numprocesses", None):
        return
    given = [*config.invocation_params.args, *os.environ.get("PYTEST_ADDOPTS", "").split()]
    if any(a == o or a.startswith(o + "=") or (o == "-n" and a.startswith("-n")) for a in given
           for o in _DIST_OPTIONS):
        return
    if config.args_source == pytest.Config.ArgsSource.ARGS and config.args and \
            all(not Path(config.invocation_params.dir, a.split("::")[0]).is_dir() for a in config.args):
        config.option.numprocesses = 0


def _module_fixtures(item) -> list[str]:
    """The module-scoped fixtures ``item`` uses, directly or through other fixtures."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return []
    return [name for name in info.names_closure
            if (defs := info.name2fixturedefs.get(name)) and defs[-1].scope == "module"]


#: The group of the tests marked ``paced``: tests that wait on the wall clock most of their time (a run paced to
#: real time, OPC UA servers and clients, a record written at its sample rate and followed). The default run gives
#: them a lane of their own: a third worker (``-n 3`` on the 2 cores) that runs this group first, at normal
#: priority, while the two other workers run the CPU-bound tests at a lower one (``LANE_NICE``), so the paced
#: tests' idle seconds are not taken from the CPU work and their pacing is not slowed by it. The lane takes CPU
#: tests too once its group is done.
PACED = "paced"
PACED_KEY = "::paced"
#: ``os.nice`` increment of a worker once it runs a test outside the paced group (it stays so): the kernel then
#: gives the paced lane's processes (children included) the CPU first when they want it
LANE_NICE = 10

#: the groups of the tests the workers collected (nodeid -> group), written by each worker at collection (the
#: same content; atomic), read by the controller's scheduler (``GroupScheduling``)
GROUPS_FILE = SESSION_CACHE / "xdist-groups.json"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """How the default run spreads the tests over the workers (``GroupScheduling``). The tests of a file that share
    a module-scoped fixture (a campaign run, a log), directly or through another test, go to one worker together,
    so the fixture is made once, not once per worker; a test marked ``@pytest.mark.xdist_group("NAME")`` goes
    with the other tests of that group; every other test is sent on its own to whichever worker is free (session
    fixtures are made once for all workers, ``shared``). The tests marked ``paced`` (and the tests that share
    a module fixture with one) form one group, ``PACED``: the lane of ``GroupScheduling``."""
    parent: dict[str, str] = {PACED_KEY: PACED_KEY}

    def root(key):
        while parent.setdefault(key, key) != key:
            key = parent[key]
        return key

    uses = {}
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            keys = [f"{item.nodeid.split('::')[0]}::{name}" for name in _module_fixtures(item)]
            if item.get_closest_marker("paced") is not None:
                keys.insert(0, PACED_KEY)   # with every test of its module-fixture groups
            for key in keys:
                parent[root(key)] = root(keys[0])
            uses[item] = keys
    members: dict[str, list[str]] = {}
    for key in list(parent):
        members.setdefault(root(key), []).append(key.split("::")[1])
    groups = {}
    for item in items:
        mark = item.get_closest_marker("xdist_group")
        if mark is not None:
            groups[item.nodeid] = str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
        elif (keys := uses[item]) and root(keys[0]) == root(PACED_KEY):
            groups[item.nodeid] = PACED
            item.add_marker(pytest.mark.xdist_group(PACED))
        elif keys:
            groups[item.nodeid] = f"{keys[0].split('::')[0]}::{'+'.join(sorted(members[root(keys[0])]))}"
            item.add_marker(pytest.mark.xdist_group(groups[item.nodeid]))
    if _WORKER:
        # the slow ones first (stable: otherwise in collection order), the same order in every worker: the
        # scheduler hands out the groups largest first and the single tests in this order, so a 20 s test is
        # not the last one a worker starts
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)
        part = GROUPS_FILE.with_name(f"{GROUPS_FILE.name}.{_WORKER}.part")
        part.write_text(json.dumps(groups), encoding="utf-8")
        os.replace(part, GROUPS_FILE)


try:
    from xdist.scheduler import LoadGroupScheduling
except ImportError:   # no pytest-xdist: nothing to schedule
    LoadGroupScheduling = None
else:
    class GroupScheduling(LoadGroupScheduling):
        """``--dist loadgroup`` with the groups of ``pytest_collection_modifyitems``. pytest-xdist 3.8.0 marks a
        group by appending ``@NAME`` to the test's node id in the worker, which pytest 9.2's structured node
        ids no longer take (pytest-xdist issue 1386: every test is scheduled on its own); the groups come from
        the workers' ``GROUPS_FILE`` instead (an ``@NAME`` suffix, where it works, is still honoured). Work
        units are handed out largest first (pytest-xdist's ``--loadscope-reorder``)."""

        _groups = None

        def _assign_work_unit(self, node):
            # the paced group is the first unit handed out (so it starts at once, on a worker of its own: a unit
            # of more than two tests keeps the scheduler from giving that worker another one until it is done)
            if PACED in self.workqueue:
                self.workqueue.move_to_end(PACED, last=False)
            super()._assign_work_unit(node)

        def _split_scope(self, nodeid: str) -> str:
            if self._groups is None:
                self._groups = json.loads(GROUPS_FILE.read_text(encoding="utf-8")) if GROUPS_FILE.exists() else {}
            return self._groups.get(nodeid) or super()._split_scope(nodeid)

    def pytest_xdist_make_scheduler(config, log):
        if config.getvalue("dist") == "loadgroup":
            return GroupScheduling(config, log)
        return None


_niced = False


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """On a pytest-xdist worker, the first test outside the paced group lowers the worker's priority for good
    (``LANE_NICE``; see ``PACED``)."""
    global _niced
    mark = item.get_closest_marker("xdist_group")
    if _WORKER and not _niced and not (mark is not None and mark.args[:1] == (PACED,)):
        os.nice(LANE_NICE)
        _niced = True


def shared(tmp_path_factory, name, make):
    """``make(folder)`` run once per test session, its result (pickled) given to every test that asks, in this
    process or in any pytest-xdist worker: the first worker to need it makes it (in a folder beside the workers'
    own base temporary folders, under a file lock there, as pytest-xdist's documentation recommends for session
    fixtures), the others wait for it and reuse it. A worker whose ``make`` fails leaves it to the next one
    (which fails the same way, with the same message). Tests must not change what it made (copy it first)."""
    if not _WORKER:
        return make(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent / "shared"
    root.mkdir(exist_ok=True)
    folder, done = root / name, root / f"{name}.pickle"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if done.exists():
            return pickle.loads(done.read_bytes())
        shutil.rmtree(folder, ignore_errors=True)   # a failed attempt of another worker
        folder.mkdir()
        result = make(folder)
        part = root / f"{name}.pickle.part"
        part.write_bytes(pickle.dumps(result))
        os.replace(part, done)
        return result


def short_trajectory(name: str, seed: int) -> str:
    """A scenario of two moves at no load, 6.4 s simulated: a log of several chunks in a few seconds."""
    return (f'name = "{name}"\nkind = "trajectory"\n[run]\nseed = {seed}\nhold_s = 3.2\n[controller]\n'
            'mode = "linear"\n[load]\npayload_kg = 0.0\n[experiment]\n'
            'points = [[0.0, 1.0, -1.0], [0.5, -1.5, 1.5]]\n')


def short_run_log(folder: Path, name: str, seed: int, index_types=None) -> Path:
    """The MCAP log of ``short_trajectory(name, seed)`` run in ``folder`` (``index_types``: the logger's
    ``mcap_log.INDEX_TYPES`` for this run, e.g. without message indexes)."""
    import twin.log.mcap_log as mcap_log
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import parse_scenario

    chosen = mcap_log.INDEX_TYPES
    if index_types is not None:
        mcap_log.INDEX_TYPES = index_types
    try:
        res = execute(parse_scenario(short_trajectory(name, seed), f"{name}.toml"), folder, progress=False)
    finally:
        mcap_log.INDEX_TYPES = chosen
    assert res.status == "ok", res.error
    return res.run_dir / f"{res.run_id}.mcap"


@contextmanager
def small_tmpfs(path: Path, size: str):
    """A tmpfs of ``size`` (mount's syntax: "600k", "8m") mounted at the new folder ``path`` for the block (the
    test is skipped where mounting needs root or is refused); unmounted after it."""
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def run_twin(*args, check_code=None, cwd=None):
    """Run the real `twin` CLI in a subprocess; returns CompletedProcess."""
    proc = subprocess.run([sys.executable, "-m", "twin.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if check_code is not None:
        assert proc.returncode == check_code, (proc.returncode, proc.stdout[-2000:], proc.stderr[-4000:])
    return proc


@pytest.fixture
def paper_csv():
    return DATA / "identification_experiments.csv"


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """The real FMUs and HLTST.ssp, built once per test session (``shared``: once for all xdist workers)."""
    from twin.fmu.build import build_all

    return shared(tmp_path_factory, "fmu", build_all)


@pytest.fixture(scope="session")
def system_fmu(fmus, tmp_path_factory):
    """HLTST.fmu (FMI 2.0, the default table), built once per test session from ``fmus`` (about 2 s)."""
    from twin.fmu.system_fmu import build_system_fmu

    def make(folder):
        build_system_fmu(folder / "HLTST.fmu", fmus, 2)
        return folder / "HLTST.fmu"

    return shared(tmp_path_factory, "system", make)


@pytest.fixture(scope="session")
def fmus3(tmp_path_factory):
    """The FMI 3.0 FMUs, HLTST.ssp and HLTST.fmu (FMI 3.0), built once per test session the way ``twin fmu build
    --fmi 3`` builds them."""
    from twin.fmu.build import build_all

    return shared(tmp_path_factory, "fmu3", lambda folder: build_all(folder, fmi=3, system=True))


def unpacked_folder() -> str:
    """A new folder in the session cache for an FMU a test unpacks itself (fmpy's ``extract`` would otherwise
    make one in the system's temporary folder and nobody would remove it); removed with the session cache."""
    (SESSION_CACHE / "unpacked").mkdir(exist_ok=True)
    return tempfile.mkdtemp(dir=SESSION_CACHE / "unpacked")


def load_slave(fmu_path, name, logging_on=True):
    """Instantiate one FMU with fmpy's FMU2Slave; returns (slave, vr, messages)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, \
        fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, calloc, free

    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path), unpacked_folder())
    messages = []

    def logger(env, inst, status, cat, msg):
        messages.append((int(status), msg.decode()))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    s.instantiate(callbacks=cb, loggingOn=logging_on)
    s._keep_cb = cb
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return s, vr, messages


#: a short campaign with rules other than the defaults (the audit must take them from the log)
SHORT_CAMPAIGN = ["experiment.runs=3", "experiment.max_deg=2", "run.settle_dwell_s=0.12", "run.read_window_s=0.05"]


@pytest.fixture(scope="session")
def signed_campaign(tmp_path_factory):
    """One short real campaign per test session, signed with a fresh key: (log path, private key, public key).
    The analysis is a cheap one (20 Monte Carlo tables, 4 mm grid): the audit redoes it with the settings the
    report states. Tests copy the log before changing anything."""
    import dataclasses
    from unittest import mock

    import twin.runner.experiments.analyze as analyze
    from twin.log.signing import keygen
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import load_scenario

    def make(root):
        private, public = keygen(root / "keys")
        scenario = load_scenario(ROOT / "scenarios" / "campaign.toml", SHORT_CAMPAIGN)
        real = analyze.run_analysis

        def cheap(settings, where, *table):
            return real(dataclasses.replace(settings, mc_tables=20, stroke_step_mm=4.0), where, *table)

        with mock.patch.object(analyze, "run_analysis", cheap):
            res = execute(scenario, root / "runs", progress=False, sign_key=private)
        assert res.status == "ok", res.error
        return res.run_dir / f"{res.run_id}.mcap", private, public

    return shared(tmp_path_factory, "signed_campaign", make)


#: the reduced campaign of ``reduced_campaign``: 2.5° identification steps, 5 validation runs per controller
REDUCED_CAMPAIGN = ["--set", "experiment.step_deg=2.5", "--set", "experiment.runs=5"]


@pytest.fixture(scope="session")
def reduced_campaign(tmp_path_factory):
    """One reduced real campaign (``REDUCED_CAMPAIGN``: every controller at 0 and 2500 kg, the analysis, the
    log) run by the `twin campaign` CLI once per test session for every worker (``shared``): (its --json
    result, the folder it ran into). Tests copy before changing anything."""
    def make(out):
        proc = run_twin("campaign", "--out", out, "--json", *REDUCED_CAMPAIGN, check_code=0)
        return json.loads(proc.stdout), out

    return shared(tmp_path_factory, "reduced_campaign", make)


@pytest.fixture(scope="session")
def identification_pair(tmp_path_factory):
    """Two identification runs of the twin (``scenarios/identification.toml``, 2.5° steps, 17 settled poses
    each), the second on a plant whose Δr4 is 0.05 mm larger (δ42 −0.25 → −0.20 mm) with another noise seed,
    and ``twin identify`` of the first: ``{"logs": {"a": mcap, "b": mcap}, "ident": identification.json}``.
    Made once per session for every worker (``shared``); tests copy before changing anything."""
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import load_scenario

    def make(d):
        logs = {}
        for name, extra in (("a", []), ("b", ["plant.delta_pitch_side2_mm=-0.20", "plant.seed=1"])):
            sc = load_scenario(ROOT / "scenarios" / "identification.toml", ["experiment.step_deg=2.5", *extra])
            res = execute(sc, d / name, progress=False)
            assert res.status == "ok", res.error
            logs[name] = res.run_dir / f"{res.run_id}.mcap"
        run_twin("identify", logs["a"], "--out", d / "ident", check_code=0)
        return {"logs": logs, "ident": d / "ident" / "identification.json"}

    return shared(tmp_path_factory, "identification_pair", make)
