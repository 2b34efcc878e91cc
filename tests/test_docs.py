"""The README and docs/ as a user reads them: links resolve, the CLI reference is current, runnable examples run.

A fenced block whose info string is ``bash run`` is a recipe this test executes (each line, in a fresh temporary
folder, with ``twin`` meaning this checkout's CLI); recipes that cannot run here are marked in the text as not run
here, and are plain ``bash`` blocks.
"""
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, run_twin

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^```bash run\n(.*?)^```", re.S | re.M)


def _targets(page: Path):
    text = page.read_text(encoding="utf-8")
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)  # links inside code blocks are code
    for m in LINK.finditer(text):
        target = m.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        yield target.split("#", 1)[0]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_and_image_resolves(page):
    missing = [t for t in _targets(page) if t and not (page.parent / t).exists()]
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def test_cli_reference_is_current():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "cli_reference.py"), "--check"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr


def test_cli_reference_names_every_subcommand_and_option():
    from twin.cli import build_parser
    import argparse

    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        assert f"## `twin {name}`" in text
        for action in p._actions:
            for opt in action.option_strings:
                if opt not in ("-h", "--help"):
                    assert f"`{opt}`" in text, (name, opt)


def test_version_prints_the_package_version():
    from importlib.metadata import version

    proc = run_twin("--version", check_code=0)
    assert proc.stdout.strip() == f"twin {version('hltst-twin')}"


def _recipes():
    for page in PAGES:
        for m in FENCE.finditer(page.read_text(encoding="utf-8")):
            yield pytest.param(page, m.group(1), id=f"{page.name}:{page.read_text(encoding='utf-8')[:m.start()].count(chr(10)) + 1}")


@pytest.mark.parametrize("page,block", list(_recipes()))
def test_runnable_recipe_runs(page, block, tmp_path):
    bindir = tmp_path / "bin"
    bindir.mkdir()
    shim = bindir / "twin"
    shim.write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -m twin.cli \"$@\"\n")
    shim.chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}", "PYTHONPATH": str(ROOT),
           "TWIN_REPO": str(ROOT)}
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, (page.name, block, proc.stdout[-2000:], proc.stderr[-3000:])
