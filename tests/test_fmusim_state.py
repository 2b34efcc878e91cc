"""The FMI reference simulator carries a state file from one process to the next (issue 23): fmusim runs each FMU to
0.5 s and writes ``--final-fmu-state-file``; a new fmusim process restores it (``--initial-fmu-state-file``: a
fresh instance, no initialisation) and runs to 1 s; its CSV equals the uninterrupted run's rows from 0.5 s, time
column included. A state of another FMU ends fmusim with an error and the loader's message.

fmusim is not part of the project: the test runs when ``$HLTST_FMUSIM`` or ``fmusim`` on PATH names it (0.0.39
built from source), and is skipped with that reason otherwise. The communication step is 2^-10 s, so that
fmusim's time grid (start + k*interval, step = next point - time) gives the same step sizes, bit for bit, whether
the run starts at 0 or at 0.5 s; with 1 ms the steps differ in their last bits across a restart, and so do the
cylinder's and the load-aware compensator's outputs (they integrate over the step).
"""
import os
import shutil
import subprocess

import pytest

FMUSIM = os.environ.get("HLTST_FMUSIM") or shutil.which("fmusim")
STEP_S = 2.0 ** -10
EMPTY_ENV = {"PATH": "/usr/bin:/bin"}
CASES = {   # start values that keep each model moving across 0.5 s
    "HydraulicCylinder": {"supply_pressure_Pa": 1.2e6, "length_cmd_mm": 204.0, "load_N": 3000.0},
    "SwingTable": {"len_pitch_side1_mm": 190.0, "len_pitch_side2_mm": 190.3, "payload_kg": 1200.0},
    "Compensator": {"mode": 4, "compliance_mm_per_kg": 0.001, "target_pitch_rad": 0.03, "p_a_pitch_side1_Pa": 5e6,
                    "p_a_pitch_side2_Pa": 5e6, "p_a_roll_side1_Pa": 4e6, "p_a_roll_side2_Pa": 4e6},
}

pytestmark = pytest.mark.skipif(FMUSIM is None, reason="no fmusim (set HLTST_FMUSIM or put fmusim 0.0.39 on PATH)")


def fmusim(fmu, tmp_path, *args, start_values=None):
    cmd = [FMUSIM, "--output-interval", repr(STEP_S), *args]
    for name, value in (start_values or {}).items():
        cmd += ["--start-value", name, repr(value)]
    return subprocess.run(cmd + [str(fmu)], capture_output=True, text=True, env=EMPTY_ENV, cwd=tmp_path, timeout=300)


def csv_rows(path):
    return path.read_text().splitlines()[1:]


@pytest.mark.parametrize("name", sorted(CASES))
def test_fmusim_state_file_resumes_in_a_new_process(fmus, tmp_path, name):
    sv = CASES[name]
    full, first, second, state = (tmp_path / n for n in ("full.csv", "first.csv", "second.csv", "state.bin"))
    for args in (("--stop-time", "1", "--output-file", str(full)),
                 ("--stop-time", "0.5", "--final-fmu-state-file", str(state), "--output-file", str(first)),
                 ("--start-time", "0.5", "--stop-time", "1", "--initial-fmu-state-file", str(state),
                  "--output-file", str(second))):
        proc = fmusim(fmus[name], tmp_path, *args, start_values=sv)
        assert proc.returncode == 0, (args, proc.stdout[-2000:], proc.stderr[-2000:])
    rows, resumed = csv_rows(full), csv_rows(second)
    assert csv_rows(first) == rows[:513] and len(rows) == 1025
    assert resumed == rows[512:]
    assert len({r.split(",", 1)[1] for r in resumed}) > 100   # the outputs move after 0.5 s


def test_fmusim_refuses_the_state_of_another_fmu(fmus, tmp_path):
    state = tmp_path / "cyl.bin"
    proc = fmusim(fmus["HydraulicCylinder"], tmp_path, "--stop-time", "0.01", "--final-fmu-state-file", str(state))
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = fmusim(fmus["SwingTable"], tmp_path, "--start-time", "0.01", "--stop-time", "0.02",
                  "--initial-fmu-state-file", str(state))
    assert proc.returncode != 0 and proc.returncode < 128   # an error status, not a signal
    assert "fmi2DeSerializeFMUstate: state of another FMU or build" in proc.stdout + proc.stderr
