"""Setting up the MCAP log of a run: metadata, artifacts and the table's /tf transform."""
from __future__ import annotations

import json
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np

from ...fmu.common import ROOT
from ...log.mcap_log import McapLogger, TransformSpec

PACKAGES = ("hltst-twin", "numpy", "scipy", "fmpy", "pythonfmu", "mcap", "mcap-protobuf-support", "protobuf",
            "foxglove-schemas-protobuf", "rerun-sdk")


def git_commit() -> str:
    """The checkout's commit (``+dirty`` with uncommitted changes), or ``unknown`` where the package is not in a
    git checkout (installed from a wheel: ``version.hltst-twin`` then says what ran) or git is missing."""
    if not (ROOT / ".git").exists() or not (ROOT / "pyproject.toml").is_file():
        return "unknown"  # site-packages (perhaps inside some other repository): not ours to ask
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict:
    out = {}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def table_quaternions(pitch_rad: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
    """Rotation of the table: pitch about the world y axis, then roll about the pitched x axis, as (k, 4) rows
    (x, y, z, w) (scalars give one row)."""
    cy, sy = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cx, sx = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    return np.stack([cy * sx, sy * cx, -sy * sx, cy * cx], axis=-1)


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested tables as dotted keys; every value as JSON text (floats round-trip exactly)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = json.dumps(v, allow_nan=True)
    return out


#: The rules a reader of the log needs to rebuild every result from the raw /fmu/* signals (``twin audit``).
RULES = {
    "rule.moves": "a move starts at the step after the compensator's target inputs are set and ends at its settle "
                  "step; moves follow each other without a gap inside a session; sessions start at their /params "
                  "records",
    "rule.settle": "settled at the first step of the move at which |velocity_mm_s| of every cylinder has been below "
                   "run.settle_velocity_mm_s for dwell = max(1, round(run.settle_dwell_s / step_s)) consecutive "
                   "steps of the move; after round(run.max_move_s / step_s) steps the move ends unsettled",
    "rule.reading_window": "measured pitch/roll = mean of table.*_measured_rad over the last "
                           "max(1, min(dwell, round(run.read_window_s / step_s))) steps of the move, ending at its "
                           "settle step; true pose and strokes at the settle step; stroke = length_min_mm (/params) "
                           "+ extension_measured_mm, mean of the layer's two cylinders",
    "rule.sessions": "campaign: session 0 = identification at 0 kg with the linear controller, then (when "
                     "load_aware is validated) identification at the largest payload, then one validation session "
                     "per payload and controller in experiment order; identification moves follow the protocol "
                     "0, +step … +max … 0, −step … −max … 0 per layer",
    "rule.validation_runs": "in a validation session, moves 1, 3, 5 … are the design runs 1, 2, 3 … of "
                            "U_runs(runs²) (the validation rows); moves 2, 4, 6 … return to level (0, 0) and are "
                            "not scored",
}


def make_logger(run_id: str, run_dir: Path, paths: dict, scenario) -> McapLogger:
    artifacts = {f"{name}{'.ssp' if name == 'HLTST' else '.fmu'}": (Path(p).read_bytes(),
                                                                     "application/zip")
                 for name, p in paths.items()}
    artifacts["scenario.toml"] = ((scenario.text or "").encode(), "application/toml")
    meta = {"run_id": run_id, "scenario": scenario.name, "kind": scenario.kind, "table": scenario.table.name,
            "git_commit": git_commit(),
            "seed": scenario.run["seed"], "python": platform.python_version(),
            **{f"version.{k}": v for k, v in package_versions().items()}, **RULES}

    return McapLogger(Path(run_dir) / f"{run_id}.mcap", meta, flatten(scenario.as_dict()), artifacts,
                      [TransformSpec("world", "table", table_transform())])


def table_transform():
    """``rows, master -> (translation, quaternions)``: the table's pose (world -> table) for a batch of steps
    (rows of ``master.values``), as the log's /tf and the live stream write it."""
    cache = {}

    def table_tf(rows, master):
        idx = cache.get(id(master))
        if idx is None:
            idx = cache[id(master)] = (master.index("table", "pitch_rad"), master.index("table", "roll_rad"))
        return (0.0, 0.0, 0.0), table_quaternions(rows[:, idx[0]], rows[:, idx[1]])
    return table_tf
