"""The FMUs in a native FMI 2.0 host (issue 12): our own C host (tests/native_host/fmi2_host.c), started with an
empty environment, runs the same plan as fmpy and must print exactly fmpy's numbers and exit with status 0."""
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from twin.cosim.ssp import read_ssp

ROOT = Path(__file__).resolve().parents[1]
HOST_SRC = ROOT / "tests" / "native_host" / "fmi2_host.c"
PARALLEL_SRC = ROOT / "tests" / "native_host" / "parallel_host.c"
FMI2_HEADERS = ROOT / "twin" / "fmu" / "native" / "fmi2"
EMPTY_ENV = {"PATH": "/usr/bin:/bin"}
ORDER = ["compensator", "cyl_pitch_1", "cyl_pitch_2", "cyl_roll_1", "cyl_roll_2", "table"]
MODELS = ("SwingTable", "Compensator", "HydraulicCylinder")

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc): the FMUs keep pythonfmu's "
                                                                     "binary and the native host cannot be built")


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    exe = tmp_path_factory.mktemp("host") / "fmi2_host"
    subprocess.run(["cc", "-O1", "-Wall", "-I", str(FMI2_HEADERS), "-o", str(exe), str(HOST_SRC), "-ldl"],
                   check=True, capture_output=True, text=True)
    return exe


@pytest.fixture(scope="module")
def unzipped(fmus, tmp_path_factory):
    """Each FMU extracted once: name → (folder, model description)."""
    base = tmp_path_factory.mktemp("unzipped")
    out = {}
    for name in MODELS:
        d = base / name
        extract(str(fmus[name]), str(d))
        if not (d / "binaries" / "linux64" / f"{name}.pythonfmu.so").exists():
            pytest.skip("the FMUs were built without the native loader (no Python headers at build time)")
        out[name] = (d, read_model_description(str(fmus[name])))
    return out


def vrs(md):
    return {v.name: v.valueReference for v in md.modelVariables}


def run_host(host, plan, tmp_path, env=None, name="plan.txt"):
    path = tmp_path / name
    path.write_text("\n".join(plan) + "\n")
    return subprocess.run([str(host), str(path)], capture_output=True, text=True, env=env or EMPTY_ENV, timeout=300)


def run_fmpy(plan):
    """The same plan, the same call sequence, through fmpy in this (Python) process; returns the printed lines."""
    fmus, slaves, states, conns, outs, order, lines = {}, {}, {}, [], [], [], []
    k = 0
    for line in plan:
        w = line.split()
        cmd = w[0]
        if cmd == "load":
            fmus[w[1]] = (w[2], w[3])
            lines.append(f"platform {w[1]} default 2.0")
        elif cmd == "inst":
            d, ident = fmus[w[2]]
            s = FMU2Slave(guid=w[3], unzipDirectory=d, modelIdentifier=ident, instanceName=w[1])
            s.instantiate(loggingOn=False)
            slaves[w[1]] = s
        elif cmd == "setup":
            slaves[w[1]].setupExperiment(startTime=0.0)
        elif cmd == "enter":
            slaves[w[1]].enterInitializationMode()
        elif cmd == "exit":
            slaves[w[1]].exitInitializationMode()
        elif cmd == "real":
            slaves[w[1]].setReal([int(w[2])], [float(w[3])])
        elif cmd == "int":
            slaves[w[1]].setInteger([int(w[2])], [int(w[3])])
        elif cmd == "conn":
            conns.append((w[1], int(w[2]), w[3], int(w[4])))
        elif cmd == "step":
            order.append(w[1])
        elif cmd == "out":
            outs.append((w[1], int(w[2])))
        elif cmd == "run":
            n, dt = int(w[1]), float(w[2])
            for _ in range(n):
                t = k * dt
                for inst in order:
                    for src, svr, dst, dvr in conns:
                        if dst == inst:
                            slaves[dst].setReal([dvr], slaves[src].getReal([svr]))
                    slaves[inst].doStep(t, dt)
                k += 1
                lines.append(" ".join(["S", str(k)] + ["%.17g" % slaves[i].getReal([vr])[0] for i, vr in outs]))
        elif cmd == "rewind":
            k = int(w[1])
        elif cmd == "save":
            if w[1] in states:
                slaves[w[1]].freeFMUstate(states.pop(w[1]))
            states[w[1]] = slaves[w[1]].getFMUstate()
        elif cmd == "restore":
            slaves[w[1]].setFMUstate(states[w[1]])
        elif cmd == "serialize":
            s = slaves[w[1]]
            data = s.serializeFMUstate(states[w[1]])
            s.freeFMUstate(states.pop(w[1]))
            states[w[1]] = s.deSerializeFMUstate(data)
            lines.append(f"serialized {w[1]} {len(data)} bytes")
        elif cmd == "free":
            inst = w[1]
            conns = [c for c in conns if inst not in (c[0], c[2])]
            outs = [o for o in outs if o[0] != inst]
            order = [o for o in order if o != inst]
            s = slaves.pop(inst)
            if inst in states:
                s.freeFMUstate(states.pop(inst))
            s.terminate()
            s.freeInstance()
        elif cmd == "unload":
            lines.append(f"unloaded {w[1]}")
        else:
            raise ValueError(cmd)
    lines.append("done")
    return lines


def same_as_fmpy(proc, plan):
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    got = [line for line in proc.stdout.splitlines() if not line.startswith("LOG ")]
    exp = run_fmpy(plan)
    assert len(got) == len(exp)
    worst = 0.0
    for g, e in zip(got, exp):
        if g.startswith("S "):
            gv, ev = [float(x) for x in g.split()[2:]], [float(x) for x in e.split()[2:]]
            assert all(math.isfinite(v) for v in gv)
            worst = max([worst] + [abs(a - b) for a, b in zip(gv, ev)])
            assert g.split()[:2] == e.split()[:2]
        else:
            assert g == e
    assert worst == 0.0  # bit for bit: %.17g round-trips a double
    return got


def init_lines(inst, params=None):
    lines = [f"setup {inst}", f"enter {inst}"]
    for vr, value in (params or {}).items():
        lines.append(f"int {inst} {vr} {value}" if isinstance(value, int) else f"real {inst} {vr} {value!r}")
    return lines + [f"exit {inst}"]


def single_plan(unzipped, name, end_with_free=True):
    """1000 steps of 1 ms with given inputs, all outputs printed; state saved, serialised and restored; then
    500 steps, a rewind to the saved state and the same 500 steps again."""
    d, md = unzipped[name]
    vr = vrs(md)
    inputs = {
        "SwingTable": {"len_pitch_side1_mm": 190.0, "len_pitch_side2_mm": 190.3, "len_roll_side1_mm": 140.0,
                       "len_roll_side2_mm": 139.8, "payload_kg": 1200.0},
        "Compensator": {"target_pitch_rad": math.radians(2.5), "target_roll_rad": math.radians(-1.5)},
        "HydraulicCylinder": {"length_cmd_mm": 190.0, "load_N": 650.0},
    }[name]
    params = {vr["mode"]: 2, vr["delta_r4_mm"]: -0.25} if name == "Compensator" else {}
    plan = [f"load f {d} {md.coSimulation.modelIdentifier}", f"inst i f {md.guid}", *init_lines("i", params)]
    plan += [f"real i {vr[k]} {v!r}" for k, v in inputs.items()]
    plan += ["step i"] + [f"out i {v.valueReference}" for v in md.modelVariables if v.causality == "output"]
    plan += ["run 1000 0.001", "save i", "serialize i", "run 500 0.001", "restore i", "rewind 1000",
             "run 500 0.001"]
    if end_with_free:
        plan += ["free i", "unload f"]
    return plan


@pytest.mark.parametrize("name", MODELS)
def test_each_fmu_runs_in_an_empty_environment_like_fmpy(host, unzipped, tmp_path, name):
    for end_with_free in (True, False, True):  # also a host that exits without freeing or unloading
        plan = single_plan(unzipped, name, end_with_free)
        lines = same_as_fmpy(run_host(host, plan, tmp_path), plan)
        rows = [line for line in lines if line.startswith("S ")]
        assert len(rows) == 2000 and rows[1000:1500] == rows[1500:]  # the restored state replays exactly
        assert lines[0] == "platform f default 2.0"


def ssp_plan(fmus, unzipped, steps=1000):
    system = read_ssp(fmus["HLTST"])
    by_model = {}
    plan = []
    for name in MODELS:
        d, md = unzipped[name]
        by_model[name] = md
        plan.append(f"load {name} {d} {md.coSimulation.modelIdentifier}")
    model_of = {}
    for comp in system.components.values():
        model = read_model_description(str(comp.fmu_path)).coSimulation.modelIdentifier
        md = by_model[model]
        model_of[comp.name] = md
        plan.append(f"inst {comp.name} {model} {md.guid}")
        plan += init_lines(comp.name, {vrs(md)[k]: v for k, v in comp.parameters.items()})
    comp = vrs(model_of["compensator"])
    plan += [f"real compensator {comp['target_pitch_rad']} {math.radians(2.0)!r}",
             f"real compensator {comp['target_roll_rad']} {math.radians(-1.0)!r}"]
    for c in system.connections:
        plan.append(f"conn {c.start_element} {vrs(model_of[c.start_element])[c.start_connector]} "
                    f"{c.end_element} {vrs(model_of[c.end_element])[c.end_connector]}")
    plan += [f"step {inst}" for inst in ORDER]
    table = vrs(model_of["table"])
    plan += [f"out table {table[k]}" for k in ("pitch_rad", "roll_rad", "pitch_measured_rad", "force_pitch_side1_N")]
    plan += [f"out {c} {vrs(model_of[c])['length_mm']}" for c in ORDER[1:5]]
    plan += [f"out compensator {comp['cmd_pitch_side1_mm']}", f"run {steps} 0.001"]
    plan += [f"free {inst}" for inst in ORDER] + [f"unload {name}" for name in MODELS]
    return plan, len(system.connections)


def test_hltst_ssp_six_instances_wired_as_in_the_ssp_like_fmpy(host, fmus, unzipped, tmp_path):
    plan, n_conn = ssp_plan(fmus, unzipped)
    assert n_conn == 24
    for _ in range(2):
        lines = same_as_fmpy(run_host(host, plan, tmp_path), plan)
    rows = [line.split() for line in lines if line.startswith("S ")]
    assert len(rows) == 1000
    assert math.degrees(float(rows[-1][2])) == pytest.approx(2.0, abs=0.2)  # the table moved to the target


def test_unload_reload_cycles_and_unloading_one_fmu_mid_run(host, unzipped, tmp_path):
    cd, cmd = unzipped["HydraulicCylinder"]
    td, tmd = unzipped["SwingTable"]
    cvr, tvr = vrs(cmd), vrs(tmd)
    plan = []
    for cycle in range(3):  # load → instantiate → run → free → dlclose, three times
        plan += [f"load cyl {cd} HydraulicCylinder", f"inst c{cycle} cyl {cmd.guid}", *init_lines(f"c{cycle}"),
                 f"real c{cycle} {cvr['length_cmd_mm']} {185.0 + cycle!r}", f"step c{cycle}",
                 f"out c{cycle} {cvr['length_mm']}", "run 50 0.001", f"free c{cycle}", "unload cyl"]
    plan += [f"load tab {td} SwingTable", f"load cyl {cd} HydraulicCylinder", f"inst t tab {tmd.guid}",
             f"inst a cyl {cmd.guid}", f"inst b cyl {cmd.guid}", *init_lines("t"), *init_lines("a"), *init_lines("b"),
             f"real a {cvr['length_cmd_mm']} 192.0", f"real b {cvr['length_cmd_mm']} 178.0",
             f"conn a {cvr['length_mm']} t {tvr['len_pitch_side1_mm']}", "step a", "step b", "step t",
             f"out t {tvr['pitch_rad']}", f"out a {cvr['length_mm']}", f"out b {cvr['length_mm']}", "run 100 0.001",
             "free t", "unload tab", "run 100 0.001",  # the table's FMU is gone; the cylinders keep stepping
             "free a", f"load tab {td} SwingTable", f"inst t2 tab {tmd.guid}", *init_lines("t2"), "step t2",
             f"out t2 {tvr['pitch_rad']}", "run 20 0.001", "free b", "free t2", "unload cyl", "unload tab"]
    for _ in range(2):
        lines = same_as_fmpy(run_host(host, plan, tmp_path), plan)
    assert lines.count("unloaded cyl") == 4 and lines[-1] == "done"


def test_missing_python_is_one_clear_message_and_a_null_instance(host, unzipped, tmp_path):
    d, md = unzipped["HydraulicCylinder"]
    plan = [f"load f {d} HydraulicCylinder", f"inst i f {md.guid}"]
    proc = run_host(host, plan, tmp_path, env={**EMPTY_ENV, "HLTST_FMU_PYTHON": "/no/such/python3"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout.splitlines()
    assert out[0] == "platform f default 2.0"  # fmi2GetTypesPlatform / fmi2GetVersion need no Python
    logs = [line for line in out if line.startswith("LOG ")]
    assert len(logs) == 1, out
    assert logs[0].startswith("LOG i 3 error: HydraulicCylinder: no usable Python runtime")
    assert "HLTST_FMU_PYTHON /no/such/python3: No such file or directory" in logs[0]
    assert "Fix: set HLTST_FMU_PYTHON=/path/to/python" in logs[0]
    assert "NULL i" in out and out[-1] == "done"


def test_lookup_order_recorded_python_then_path_and_numpy_checked(host, unzipped, tmp_path):
    """Without HLTST_FMU_PYTHON: the interpreter recorded at build time, else python3 on PATH; one without numpy
    is refused with the reason; HLTST_FMU_PYTHON naming a working interpreter is used."""
    src, md = unzipped["HydraulicCylinder"]
    d = tmp_path / "fmu"
    shutil.copytree(src, d)
    (d / "resources" / "hltst_python.txt").write_text("executable /no/such/recorded/python\n")
    venv = tmp_path / "venv"  # a real CPython without numpy
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    bindir = venv / "bin"  # its python3 first on PATH
    plan = [f"load f {d} HydraulicCylinder", f"inst i f {md.guid}"]
    proc = run_host(host, plan, tmp_path, env={"PATH": f"{bindir}:/usr/bin:/bin"})
    assert proc.returncode == 0 and "NULL i" in proc.stdout, proc.stdout + proc.stderr
    (log,) = [line for line in proc.stdout.splitlines() if line.startswith("LOG ")]
    assert "the Python that built the FMU /no/such/recorded/python: No such file or directory" in log
    assert f"python3 on PATH {bindir}/python3: has no usable numpy: No module named 'numpy'" in log
    assert log.index("built the FMU") < log.index("on PATH")
    # the override wins over both, and runs
    plan = plan + [*init_lines("i"), "step i", f"out i {vrs(md)['length_mm']}", "run 20 0.001", "free i"]
    proc = run_host(host, plan, tmp_path, env={"PATH": f"{bindir}:/usr/bin:/bin", "HLTST_FMU_PYTHON": sys.executable})
    same_as_fmpy(proc, plan)


def test_a_virtual_environment_is_started_as_itself(host, unzipped, tmp_path):
    """HLTST_FMU_PYTHON = a venv's python: the interpreter started inside the host reads that venv's site-packages
    (a .pth file there records the process id and sys.prefix of every interpreter that reads it). The venv sees
    the suite's interpreter's packages (tests/venvs.py), numpy among them, whichever interpreter that is."""
    from venvs import make_venv

    venv = tmp_path / "venv"
    make_venv(venv)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    mark = tmp_path / "mark.txt"
    (site / "hltst_mark.pth").write_text(
        f"import os, sys; open({str(mark)!r}, 'a').write('%d %s\\n' % (os.getpid(), sys.prefix))\n")
    d, md = unzipped["HydraulicCylinder"]
    plan = [f"load f {d} HydraulicCylinder", f"inst i f {md.guid}", *init_lines("i"), "step i",
            f"out i {vrs(md)['length_mm']}", "run 20 0.001", "free i"]
    path = tmp_path / "plan.txt"
    path.write_text("\n".join(plan) + "\n")
    proc = subprocess.Popen([str(host), str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**EMPTY_ENV, "HLTST_FMU_PYTHON": str(venv / "bin" / "python")})
    out, err = proc.communicate(timeout=120)
    same_as_fmpy(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), plan)
    seen = dict(line.split(" ", 1) for line in mark.read_text().splitlines())
    assert seen.get(str(proc.pid)) == str(venv), (proc.pid, seen)  # the host process itself, prefix = the venv


def test_several_fmus_instantiated_at_once_from_threads(unzipped, tmp_path):
    """Three FMUs (three copies of the loader) instantiated at the same moment from three threads: Python is
    started once, every instance runs 1000 steps, the host exits with status 0 (repeated)."""
    exe = tmp_path / "parallel_host"
    subprocess.run(["cc", "-O1", "-Wall", "-I", str(FMI2_HEADERS), "-o", str(exe), str(PARALLEL_SRC), "-ldl",
                    "-lpthread"], check=True, capture_output=True, text=True)
    args = [str(x) for name in MODELS for x in (unzipped[name][0], name, unzipped[name][1].guid)]
    for _ in range(3):
        proc = subprocess.run([str(exe), *args], capture_output=True, text=True, env=EMPTY_ENV, timeout=300)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert sorted(proc.stdout.split("\n")[:-1]) == sorted(f"{name} ok" for name in MODELS)
