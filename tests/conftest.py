import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"

#: One cache folder per test session, for this process and every process it starts (XDG_CACHE_HOME): the FMUs
#: that runs build on demand are built once per session (about 3 s, FMI 3.0 another 3 s when a test needs them),
#: and the suite writes nothing into ~/.cache or the checkout (Hypothesis' example database goes here too, not
#: into ./.hypothesis). Removed when the session ends.
SESSION_CACHE = Path(tempfile.mkdtemp(prefix="hltst-test-cache-"))
os.environ["XDG_CACHE_HOME"] = str(SESSION_CACHE)
os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = str(SESSION_CACHE / "hypothesis")


def pytest_unconfigure(config):
    shutil.rmtree(SESSION_CACHE, ignore_errors=True)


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
    """The real FMUs and HLTST.ssp, built once per test session."""
    from twin.fmu.build import build_all

    return build_all(tmp_path_factory.mktemp("fmu"))


@pytest.fixture(scope="session")
def system_fmu(fmus, tmp_path_factory):
    """HLTST.fmu (FMI 2.0, the default table), built once per test session from ``fmus`` (about 2 s)."""
    from twin.fmu.system_fmu import build_system_fmu

    out = tmp_path_factory.mktemp("system") / "HLTST.fmu"
    build_system_fmu(out, fmus, 2)
    return out


@pytest.fixture(scope="session")
def fmus3(tmp_path_factory):
    """The FMI 3.0 FMUs, HLTST.ssp and HLTST.fmu (FMI 3.0), built once per test session the way ``twin fmu build
    --fmi 3`` builds them."""
    from twin.fmu.build import build_all

    return build_all(tmp_path_factory.mktemp("fmu3"), fmi=3, system=True)


def load_slave(fmu_path, name, logging_on=True):
    """Instantiate one FMU with fmpy's FMU2Slave; returns (slave, vr, messages)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, \
        fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, calloc, free

    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path))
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

    root = tmp_path_factory.mktemp("signed_campaign")
    private, public = keygen(root / "keys")
    scenario = load_scenario(ROOT / "scenarios" / "campaign.toml", SHORT_CAMPAIGN)
    real = analyze.run_analysis

    def cheap(settings, where, *table):
        return real(dataclasses.replace(settings, mc_tables=20, stroke_step_mm=4.0), where, *table)

    with mock.patch.object(analyze, "run_analysis", cheap):
        res = execute(scenario, root / "runs", progress=False, sign_key=private)
    assert res.status == "ok", res.error
    return res.run_dir / f"{res.run_id}.mcap", private, public
