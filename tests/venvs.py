"""Virtual environments for the tests, made from the interpreter that runs the suite.

``python -m venv --system-site-packages`` exposes the *base* interpreter's site-packages, which is not what the
suite's interpreter imports when the suite itself runs in a venv: a newcomer's fresh venv has the lock installed
over a system Python that has none of it, so such a venv lacks every dependency. ``make_venv`` writes instead a
``.pth`` file into the new venv naming the site folders of the running interpreter, as a fresh process of it
(no PYTHONPATH) finds them: the venv imports what the suite's interpreter imports, whichever one that is (the
machine's Python or an activated venv). Folders that hold a ``twin`` package (a checkout on the path) are left
out: the venv gets twin only from what is installed into it. ``hide`` leaves named distributions out: a real
interpreter without that package (its site folders are then seen through a folder of links to every entry but
the hidden distribution's files).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import pytest


def clean_env(**extra) -> dict:
    """The environment of a user's shell: no PYTHONPATH pointing into the checkout, no active venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return {**env, **extra}


def sys_path_of(python) -> list[str]:
    """``sys.path`` of a fresh process of ``python`` (started in an empty folder, no PYTHONPATH), without its
    first entry (the folder of the script, here the empty folder)."""
    with tempfile.TemporaryDirectory() as cwd:
        proc = subprocess.run([str(python), "-c", "import json, sys; print(json.dumps(sys.path[1:]))"],
                              capture_output=True, text=True, cwd=cwd, env=clean_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


def _files_of(names) -> dict[str, set[str]]:
    """site folder -> top-level entries that belong to the distributions ``names``."""
    out: dict[str, set[str]] = {}
    for name in names:
        try:
            dist = distribution(name)
        except PackageNotFoundError:
            continue
        site = str(Path(dist.locate_file("")).resolve())
        out.setdefault(site, set()).update(f.parts[0] for f in dist.files or () if f.parts and f.parts[0] != "..")
    return out


def make_venv(path: Path, *, hide=()) -> Path:
    """A venv at ``path`` (no pip of its own) that sees the running interpreter's site folders, less the
    distributions ``hide``; returns its python. Skips the test where ``python -m venv`` does not work."""
    path = Path(path)
    proc = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], capture_output=True,
                          text=True, env=clean_env(), timeout=300)
    if proc.returncode != 0:
        pytest.skip(f"python -m venv does not work here: {proc.stderr.strip()[-300:]}")
    py = path / "bin" / "python"
    own = set(sys_path_of(py))  # its standard library (the same base as ours) and its own site-packages
    seen = [p for p in sys_path_of(sys.executable)
            if p not in own and Path(p).is_dir() and not (Path(p) / "twin" / "__init__.py").exists()]
    hidden = _files_of(hide)
    dirs = []
    for i, d in enumerate(seen):
        drop = hidden.get(str(Path(d).resolve()), set())
        if drop:  # the same folder through links to every entry but the hidden ones
            farm = path / "seen" / str(i)
            farm.mkdir(parents=True)
            for entry in Path(d).iterdir():
                if entry.name not in drop:
                    (farm / entry.name).symlink_to(entry)
            d = str(farm)
        dirs.append(d)
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, env=clean_env(), check=True).stdout.strip()
    Path(site, "_hltst_test_running_interpreter.pth").write_text("".join(f"{d}\n" for d in dirs), encoding="utf-8")
    return py
