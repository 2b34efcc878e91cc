"""Stops and write errors keep what was recorded: SIGTERM/SIGHUP/SIGINT on a real `twin` process, a fault, a full
disk (2 MiB tmpfs) and a read-only output folder."""
import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from twin.log.verify import verify

from conftest import ROOT, run_twin

SMALL_ID = ["run", str(ROOT / "scenarios" / "identification.toml"), "--set", "experiment.max_deg=2"]
SMALL_CAMPAIGN = ["campaign", "--set", "experiment.step_deg=2.5", "--set", "experiment.max_deg=2.5", "--set",
                  "experiment.runs=3", "--set", "experiment.payloads_kg=[0.0]", "--set",
                  'experiment.controllers=["linear"]']


def _start(args, out):
    return subprocess.Popen([sys.executable, "-m", "twin.cli", *args, "--out", str(out), "--progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def _wait_moves(proc, n):
    """Read the progress bar on stderr until n moves are done; returns what was read."""
    buf = ""
    while True:
        ch = proc.stderr.read(1)
        if not ch:
            raise AssertionError(f"the run ended before {n} moves: {buf[-2000:]}")
        buf += ch
        if ch in "\r\n":
            done = re.findall(r"\| (\d+)/(\d+)", buf)
            if done and int(done[-1][0]) >= n:
                return buf


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_stop_like_ctrl_c(tmp_path, sig):
    proc = _start(SMALL_ID, tmp_path)
    _wait_moves(proc, 2)
    proc.send_signal(getattr(signal, sig))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err, err
    assert f"interrupted by {sig}" in err
    run_dir = next(tmp_path.iterdir())
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["signals"] == [sig] and status["sim_time_s"] > 0
    rows = list(csv.DictReader(open(run_dir / "identification.csv")))
    report = json.loads((run_dir / "report.json").read_text())
    assert report["partial"] and report["rows_done"]["identification"] == len(rows) >= 2
    log = run_dir / f"{run_dir.name}.mcap"
    checks = {c.name: c for c in verify(log)}
    assert all(c.ok for c in checks.values()), checks  # the log was finished: run_end, summary, manifest
    assert "run_end" in checks["counts"].detail


def test_sigkill_leaves_status_running_and_a_recoverable_log(tmp_path):
    proc = _start(SMALL_ID, tmp_path / "out")
    _wait_moves(proc, 6)  # > 1 chunk (~850 steps) written
    proc.kill()
    proc.communicate(timeout=60)
    run_dir = next((tmp_path / "out").iterdir())
    assert json.loads((run_dir / "status.json").read_text())["status"] == "running"
    res = json.loads(run_twin("verify", run_dir / f"{run_dir.name}.mcap", "--recover", tmp_path / "r.mcap",
                              "--json").stdout)
    assert res["recovered"]["chunks"] >= 1 and res["recovered"]["truncated"]
    assert all(c.ok for c in verify(tmp_path / "r.mcap"))


def test_sigint_during_the_analysis_phase_interrupts(tmp_path):
    proc = _start(SMALL_CAMPAIGN, tmp_path)
    import time

    deadline = time.time() + 120
    while not list(tmp_path.glob("*/analysis")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    run_dir = next(tmp_path.iterdir())
    status = json.loads((run_dir / "status.json").read_text())
    assert proc.returncode == 1 and status["status"] == "interrupted", (status, err[-2000:])
    report = json.loads((run_dir / "report.json").read_text())
    assert report["partial"] and "analysis" in report["partial_reason"] and "analysis" not in report
    assert report["validation"]  # the simulation results are all there
    assert (run_dir / "validation.csv").stat().st_size > 0 and (run_dir / "identification.csv").stat().st_size > 0
    assert "Partial report" in (run_dir / "report.md").read_text()


@pytest.mark.parametrize("scenario,sets,stem,total", [
    ("identification.toml", ["--set", "experiment.max_deg=2"], "identification", 18),
    ("trajectory_demo.toml", [], "trajectory", 5),
])
def test_a_fault_writes_the_rows_done(tmp_path, scenario, sets, stem, total):
    scen = tmp_path / "f.toml"
    scen.write_text((ROOT / "scenarios" / scenario).read_text() +
                    '\n[[faults]]\ntime_s = 3.2\ninstance = "cyl_roll_1"\nkind = "fmu_error"\n')
    proc = run_twin("run", scen, "--out", tmp_path / "out", *sets, "--json")
    assert proc.returncode == 1
    res = json.loads(proc.stdout)
    run_dir = Path(res["run_dir"])
    rows = list(csv.DictReader(open(run_dir / f"{stem}.csv")))
    report = json.loads((run_dir / "report.json").read_text())
    assert res["status"] == "failed" and report["partial"] and report["status"] == "failed"
    assert 1 <= len(rows) == report["rows_done"][stem] < total
    assert float(rows[-1].get("time_s", 0.0)) <= 3.2


def _root_mount(*args):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a test file system (tmpfs / read-only bind mount)")
    proc = subprocess.run(["mount", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"mount {' '.join(args)} is not possible here: {proc.stderr.strip()}")


@pytest.fixture
def full_disk(tmp_path):
    d = tmp_path / "tiny"
    d.mkdir()
    _root_mount("-t", "tmpfs", "-o", "size=2m", f"tmpfs-{uuid.uuid4().hex[:6]}", str(d))
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)


@pytest.fixture
def read_only(tmp_path):
    src, d = tmp_path / "src", tmp_path / "ro"
    src.mkdir()
    d.mkdir()
    _root_mount("--bind", str(src), str(d))
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(d)], capture_output=True).returncode != 0:
            pytest.skip("cannot remount the bind mount read-only")
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)


def test_full_disk_says_so_and_keeps_the_log_recoverable(full_disk, tmp_path):
    proc = run_twin("run", ROOT / "scenarios" / "trajectory_demo.toml", "--out", full_disk,
                    "--set", "run.hold_s=4.0")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "no space left on device while writing" in proc.stderr and ".mcap" in proc.stderr
    run_dir = next(full_disk.iterdir())
    assert json.loads((run_dir / "scenario.json").read_text())["name"]  # never a 0-byte scenario.json
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "failed" and "no space left on device" in status["error"]
    log = run_dir / f"{run_dir.name}.mcap"
    code = run_twin("verify", log, "--recover", tmp_path / "rec.mcap", "--json")
    res = json.loads(code.stdout)
    assert res["recovered"]["chunks"] >= 1 and res["recovered"]["attachments"] >= 5
    assert all(c.ok for c in verify(tmp_path / "rec.mcap"))
    assert not list(run_dir.glob(".*.tmp"))


@pytest.mark.parametrize("args", [
    ["run", str(ROOT / "scenarios" / "identification.toml"), "--set", "experiment.max_deg=1"],
    ["campaign"],
    ["identify", str(ROOT / "tests" / "data" / "identification_experiments.csv"), "--out", "{ro}/id"],
    ["analyze", "--out", "{ro}/an", "--stroke-step", "5", "--mc-tables", "10"],
    ["verify", "{log}", "--recover", "{ro}/r.mcap"],
])
def test_read_only_output_is_one_clear_sentence(read_only, tmp_path, args):
    log = tmp_path / "src.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    args = [a.format(ro=read_only, log=log) for a in args]
    if args[0] in ("run", "campaign"):
        args += ["--out", str(read_only)]
    import contextlib
    import io

    from twin.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(args)  # in-process: the same main() as the `twin` command, without a new interpreter
    err = err.getvalue()
    assert code == 1 and "Traceback" not in err, err[-3000:]
    assert re.search(rf"cannot write {re.escape(str(read_only))}\S*: read-only file system", err), err


@pytest.mark.parametrize("args", [
    ["run", str(ROOT / "scenarios" / "identification.toml"), "--out", "{d}"],
    ["identify", str(ROOT / "tests" / "data" / "identification_experiments.csv"), "--out", "{d}/id"],
    ["analyze", "--out", "{d}/an", "--stroke-step", "5", "--mc-tables", "10"],
    ["verify", "{log}", "--recover", "{d}/r.mcap"],
])
def test_a_disk_already_full_is_one_clear_sentence(full_disk, tmp_path, args):
    import contextlib
    import io

    from twin.cli import main

    with open(full_disk / "filler", "wb") as fh:  # fill the 2 MiB file system
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError:
            pass
    log = tmp_path / "src.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([a.format(d=full_disk, log=log) for a in args])
    err = err.getvalue()
    assert code == 1 and "Traceback" not in err, err[-3000:]
    assert re.search(rf"no space left on device while writing {re.escape(str(full_disk))}/\S+", err), err
    if args[0] == "run":  # not even status.json fits: the message says so
        assert "status.json could not be written" in err
    leftovers = [p.name for p in full_disk.rglob("*") if p.name.startswith(".")]
    assert not leftovers  # no temporaries left behind


def test_a_stop_inside_an_import_of_the_analysis_still_interrupts(tmp_path, monkeypatch):
    """Ctrl-C that lands inside an extension module's import surfaces as that import's error (e.g. "ImportError:
    initialization failed"), not as KeyboardInterrupt: with a stop requested it is a stop, not an internal error."""
    import time

    import twin.runner.experiments.analyze as analyze
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import load_scenario

    def interrupted_import(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt as exc:
            raise ImportError("initialization failed") from exc
        raise AssertionError("no stop arrived")

    monkeypatch.setattr(analyze, "run_analysis", interrupted_import)
    overrides = [a for a in SMALL_CAMPAIGN[1:] if a != "--set"]
    scenario = load_scenario(ROOT / "scenarios" / "campaign.toml", overrides)
    result = execute(scenario, tmp_path, progress=False)
    assert result.status == "interrupted", result.error
    report = json.loads((result.run_dir / "report.json").read_text())
    assert report["partial"] and "analysis" in report["partial_reason"]


def test_an_analysis_error_without_a_stop_is_still_an_internal_error(tmp_path, monkeypatch):
    import twin.runner.experiments.analyze as analyze
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import load_scenario

    def broken(*args, **kwargs):
        raise ImportError("initialization failed")

    monkeypatch.setattr(analyze, "run_analysis", broken)
    overrides = [a for a in SMALL_CAMPAIGN[1:] if a != "--set"]
    result = execute(load_scenario(ROOT / "scenarios" / "campaign.toml", overrides), tmp_path, progress=False)
    assert result.status == "failed" and "internal error: ImportError" in result.error


def test_the_report_figures_need_no_import_after_the_simulation(tmp_path):
    """A stop during the analysis can land inside the first import of an extension module (matplotlib's Agg
    renderer was one: the partial report then failed with "type RendererAgg is already registered"). A run that
    will analyse loads the report's figure module, and with it that renderer, before its first step; one that
    will not (the sweep's tasks, the audit's re-execution, every kind but a campaign) does not pay for
    matplotlib."""
    code = ("import sys, pathlib\n"
            "from twin.runner.experiments import run\n"
            "from twin.runner.inputs.scenario import load_scenario\n"
            "def first_step(*a):\n"
            "    print('matplotlib.backends._backend_agg' in sys.modules)\n"
            "    raise SystemExit(0)\n"
            "run._dispatch = first_step\n"
            "print('matplotlib.backends._backend_agg' in sys.modules)\n"
            f"run.execute(load_scenario(pathlib.Path({str(ROOT / 'scenarios')!r}) / sys.argv[2]), "
            f"pathlib.Path({str(tmp_path)!r}), progress=False, log=False, analysis=sys.argv[1] == 'yes')\n")
    for analysis, scenario, loaded in (("yes", "campaign.toml", "True"), ("no", "campaign.toml", "False"),
                                       ("yes", "trajectory_demo.toml", "False")):
        proc = subprocess.run([sys.executable, "-c", code, analysis, scenario], capture_output=True, text=True,
                              cwd=ROOT)
        assert proc.returncode == 0 and proc.stdout.split() == ["False", loaded], (analysis, proc.stdout,
                                                                                   proc.stderr[-2000:])
