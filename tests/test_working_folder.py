"""Every `twin` command writes in the folder it is started in only what it documents (issue 30): `--out` (or
its documented default under ./logs), `twin fmu build`'s ./build/fmu, the file a `--save`/`--csv`/`--recover`
names; nothing at all for the commands that write nothing (`--no-log` shadow, verify, audit, …). The FMUs that
runs build on demand go to the cache folder (tests/test_fmu_cache.py), Dask's scratch space and other temporaries
to the temporary folder, matplotlib's settings to ~/.config.

Each command runs in a fresh empty folder with HOME pointed at a temporary folder and XDG_CACHE_HOME at the
session's cache (conftest.py; the FMUs are built once), with small options. Slow end to end: about 80 s here
(2 cores shared, load average 4–5; 19 commands, each a fresh interpreter). `twin sweep` is checked in
tests/test_sweep.py (its sweep runs in an empty folder: the Dask cluster costs ~15 s, not paid twice).
`twin bench` is left out: it needs a checkout and a minute, and its benchmarks write only into temporary folders.
The servers (`twin serve`, `twin rehearse`) run until SIGTERM and must write nothing; a last test checks that every
command of the parser is covered here or named with the reason.
"""
import csv
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import DATA, ROOT, SHORT_CAMPAIGN

SMALL = [x for kv in [*SHORT_CAMPAIGN, 'experiment.controllers=["linear","compensated"]',
                      "experiment.payloads_kg=[0.0]"] for x in ("--set", kv)]


@pytest.fixture(scope="module")
def inputs(signed_campaign, tmp_path_factory):
    """A copy of the session's short campaign log, a record exported from it, its validation rows as a real
    table's measured poses."""
    d = tmp_path_factory.mktemp("inputs")
    shutil.copytree(signed_campaign[0].parent, d / "run")   # the log with its manifest and signature
    log = d / "run" / signed_campaign[0].name
    record = d / "record.csv"
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "shadow", "--export-record", log, record, "--rate", "100"],
                          capture_output=True, text=True, cwd=d, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    measured = d / "measured.csv"
    with open(signed_campaign[0].parent / "validation.csv") as fh, open(measured, "w", newline="") as fo:
        w = csv.writer(fo)
        w.writerow(["controller", "payload_kg", "target_pitch_deg", "target_roll_deg", "measured_pitch_deg",
                    "measured_roll_deg"])
        for r in csv.DictReader(fh):
            w.writerow([r["controller"], r["payload_kg"]] + [repr(math.degrees(float(r[k]))) for k in (
                "target_pitch_rad", "target_roll_rad", "pitch_measured_rad", "roll_measured_rad")])
    return {"log": log, "record": record, "measured": measured}


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir())


def _only(*patterns, must=()):
    """Every file written matches one of ``patterns`` (fnmatch on the path, ``*`` crosses folders), and each of
    ``must`` matches at least one."""
    import fnmatch

    def check(files):
        stray = [f for f in files if not any(fnmatch.fnmatch(f, p) for p in patterns)]
        assert not stray, f"not documented: {stray}"
        for p in must:
            assert any(fnmatch.fnmatch(f, p) for f in files), f"missing {p}: {files}"
        assert files, "wrote nothing"
    return check


def _nothing(files):
    assert files == [], f"wrote {files}"


CASES = {
    "version": (["--version"], _nothing),
    "design": (["design", "--runs", "5"], _nothing),
    "commands": (["commands", "--pitch", "1", "--roll", "1"], _nothing),
    "commands --csv": (["commands", "--pitch", "1", "--roll", "1", "--csv", "sp.csv"], _only("sp.csv")),
    "identify": (["identify", DATA / "identification_experiments.csv"], _nothing),
    "identify --out": (["identify", DATA / "identification_experiments.csv", "--out", "id"],
                       _only("id/*", must=["id/identification.json"])),
    "analyze": (["analyze", "--mc-tables", "10", "--stroke-step", "5"],
                _only("logs/analysis/*", must=["logs/analysis/analysis.json"])),
    "campaign": (["campaign", *SMALL], _only("logs/campaign-*/*", must=["logs/campaign-*/campaign-*.mcap"])),
    "run --no-log": (["run", ROOT / "scenarios" / "identification.toml", "--set", "experiment.step_deg=2.5",
                      "--no-log"], _only("logs/identification-*/*", must=["logs/*/report.json"])),
    "verify": (["verify", "{log}"], _nothing),
    "verify --recover": (["verify", "{log}", "--recover", "r.mcap"], _only("r.mcap", "r.manifest.json",
                                                                        must=["r.mcap"])),
    "audit": (["audit", "{log}", "--no-resimulate"], _nothing),
    "replay --save": (["replay", "{log}", "--save", "x.rrd"], _only("x.rrd")),
    "replay": (["replay", "{log}"], _nothing),   # no display: the .rrd beside the log (checked below)
    "shadow --no-log": (["shadow", "{record}", "--no-log"], _nothing),
    "shadow": (["shadow", "{record}"], _only("logs/shadow/record/*", must=["logs/shadow/record/shadow.json"])),
    "shadow --export-record": (["shadow", "--export-record", "{log}", "out.csv"], _only("out.csv")),
    "validate": (["validate", "{measured}", "--bootstrap", "100"], _nothing),
    "keygen": (["keygen", "k"], _only("k/twin-signing.key", "k/twin-signing.pub", must=["k/twin-signing.pub"])),
    "fmu build": (["fmu", "build"], _only("build/fmu/*", must=[f"build/fmu/{n}" for n in (
        "SwingTable.fmu", "Compensator.fmu", "HydraulicCylinder.fmu", "HLTST.ssp")])),
}


@pytest.mark.parametrize("name", list(CASES))
def test_a_command_writes_only_what_it_documents(name, inputs, tmp_path):
    args, check = CASES[name]
    work, home = tmp_path / "work", tmp_path / "home"
    work.mkdir()
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(PYTHONPATH=str(ROOT), HOME=str(home))   # XDG_CACHE_HOME: the session's cache (conftest.py)
    args = [str(a).format(**inputs) for a in args]
    beside = set(inputs["log"].parent.iterdir())
    proc = subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, cwd=work,
                          env=env, timeout=600)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    check(_files(work))
    new = set(inputs["log"].parent.iterdir()) - beside   # beside the inputs: only replay's documented LOG.rrd
    if name == "replay":
        assert new == {inputs["log"].with_suffix(".rrd")}
        inputs["log"].with_suffix(".rrd").unlink()
    else:
        assert not new, new
    stray = [f for f in _files(home) if not f.startswith(".config/")]   # matplotlib's settings folder, if any
    assert not stray, stray
    if name == "run --no-log":
        assert not [f for f in _files(work) if f.endswith(".mcap")]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: the commands that serve until stopped: run in an empty folder, stopped with SIGTERM once they say they serve
#: (rehearse also ends by itself after --duration-s); they write nothing
SERVERS = {
    "serve": ["serve", "--opcua", "{port}", "--delta-r4", "-0.25", "--delta-r5", "-0.65"],
    "rehearse": ["rehearse", "--opcua", "{port}", "--duration-s", "30"],
}


@pytest.mark.parametrize("name", list(SERVERS))
def test_a_server_command_writes_nothing(name, tmp_path):
    import signal
    import time

    work, home = tmp_path / "work", tmp_path / "home"
    work.mkdir()
    home.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HOME": str(home)}
    args = [a.format(port=_free_port()) for a in SERVERS[name]]
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", *args], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line, deadline = "", time.monotonic() + 120
        while "opc.tcp://" not in line and time.monotonic() < deadline and proc.poll() is None:
            line = proc.stderr.readline()
        assert "opc.tcp://" in line, (line, proc.poll())
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, (proc.returncode, err[-3000:])
    assert _files(work) == [], _files(work)
    stray = [f for f in _files(home) if not f.startswith(".config/")]
    assert not stray, stray


#: commands checked elsewhere, with the reason
ELSEWHERE = {"sweep": "tests/test_sweep.py runs its sweep in an empty folder",
             "bench": "needs a checkout and minutes; its benchmarks write only into temporary folders"}


def test_every_command_is_checked():
    import argparse

    from twin.cli import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    covered = {args[0] for args, _ in CASES.values() if not args[0].startswith("-")} | set(SERVERS) | set(ELSEWHERE)
    assert set(sub.choices) <= covered, f"commands with no working-folder check: {set(sub.choices) - covered}"
