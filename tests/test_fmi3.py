"""The FMI 3.0 FMUs (issue 23): built with pythonfmu3 from the same slave modules, validated by fmpy, equal to the
FMI 2.0 FMUs bit for bit, run by our master and by our own C FMI 3.0 host (tests/native_host/fmi3_host.c) from an
empty environment, exactly as fmpy runs them."""
import json
import math
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from conftest import ROOT, run_twin, unpacked_folder
from twin.cosim.master import Master
from twin.cosim.ssp import read_ssp
from twin.fmu.fmi3 import fmi3_source

HOST_SRC = ROOT / "tests" / "native_host" / "fmi3_host.c"
FMI3_HEADERS = ROOT / "twin" / "fmu" / "native" / "fmi3"
EMPTY_ENV = {"PATH": "/usr/bin:/bin"}
ORDER = ["compensator", "cyl_pitch_1", "cyl_pitch_2", "cyl_roll_1", "cyl_roll_2", "table"]
MODELS = ("SwingTable", "Compensator", "HydraulicCylinder")
INPUTS = {
    "SwingTable": {"len_pitch_side1_mm": 190.0, "len_pitch_side2_mm": 190.3, "len_roll_side1_mm": 140.0,
                   "len_roll_side2_mm": 139.8, "payload_kg": 1200.0},
    "Compensator": {"target_pitch_rad": math.radians(2.5), "target_roll_rad": math.radians(-1.5)},
    "HydraulicCylinder": {"length_cmd_mm": 190.0, "load_N": 650.0},
}
needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc): the FMUs keep pythonfmu3's "
                                                                   "binary and the native host cannot be built")


def vrs(md):
    return {v.name: v.valueReference for v in md.modelVariables}


@pytest.mark.parametrize("name", MODELS)
def test_fmi3_fmu_validates_with_units_time_and_state_flags(fmus3, name):
    assert validate_fmu(str(fmus3[name])) == []
    md = read_model_description(str(fmus3[name]))
    assert md.fmiVersion == "3.0" and md.coSimulation.modelIdentifier == name
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate   # fmpy's attribute names
    assert float(md.defaultExperiment.stepSize) == pytest.approx(0.001)
    (time,) = [v for v in md.modelVariables if v.causality == "independent"]
    assert time.name == "time" and time.unit == "s"
    for v in md.modelVariables:
        assert v.description, v.name
        if v.type == "Float64" and v.name.endswith(("_mm", "_rad", "_N", "_Pa", "_kg")):
            assert v.unit, v.name
    assert {u.name for u in md.unitDefinitions} >= {v.unit for v in md.modelVariables if v.unit}
    with zipfile.ZipFile(fmus3[name]) as z:
        names = set(z.namelist())
    suffix = f"{name.lower()}_fmi3"   # module names of their own: FMI 2.0 and 3.0 FMUs share one interpreter
    assert f"resources/hltst_core_{suffix}/plant.py" in names and f"resources/hltst_core_{suffix}/identify.py" \
        not in names
    assert not any(n.startswith("sources/") for n in names)


def test_fmi3_build_cli_is_reproducible_and_carries_the_loader(fmus3, tmp_path):
    """``twin fmu build --fmi 3`` builds the same bytes as the fixture's build; the binaries are the loader and
    pythonfmu3's binary beside it."""
    proc = run_twin("fmu", "build", "--fmi", "3", "--out", tmp_path / "cli", "--json", check_code=0)
    again = json.loads(proc.stdout)
    assert set(again) == {*MODELS, "HLTST", "HLTST.fmu"}
    assert "x86_64-linux" in proc.stderr and "x86_64-windows" in proc.stderr   # what the build produced
    for name in (*MODELS, "HLTST", "HLTST.fmu"):
        assert Path(again[name]).read_bytes() == Path(fmus3[name]).read_bytes(), name
    proc = run_twin("fmu", "build", "--fmi", "4", "--out", tmp_path / "bad")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr and not (tmp_path / "bad").exists()
    with zipfile.ZipFile(fmus3["SwingTable"]) as z:
        names = set(z.namelist())
        if "binaries/x86_64-linux/SwingTable.pythonfmu.so" not in names:
            pytest.skip("built without the native loader (no C compiler or Python headers)")
        loader, pythonfmu3 = z.read("binaries/x86_64-linux/SwingTable.so"), \
            z.read("binaries/x86_64-linux/SwingTable.pythonfmu.so")
    if shutil.which("nm") is None:
        pytest.skip("no nm to read the binaries' symbol tables")
    undefined = {}
    for label, data in (("loader", loader), ("pythonfmu3", pythonfmu3)):
        p = tmp_path / f"{label}.so"
        p.write_bytes(data)
        out = subprocess.run(["nm", "-D", "--undefined-only", str(p)], capture_output=True, text=True, check=True)
        undefined[label] = [w.split()[-1] for w in out.stdout.splitlines() if w.split()[-1].startswith("Py")]
    assert len(undefined["pythonfmu3"]) == 39      # why the loader exists: no libpython is linked
    assert undefined["loader"] == []               # every Python function through dlsym


def test_staging_refuses_what_it_cannot_adapt():
    src = "from pythonfmu import (Fmi2Slave,\n    Real)\nclass A(HltstSlave):\n    pass\n"
    with pytest.raises(ValueError, match="one-line"):
        fmi3_source(src, "a_fmi3")
    with pytest.raises(ValueError, match="exactly one"):
        fmi3_source("class A(Other):\n    pass\n", "a_fmi3")
    out = fmi3_source("from pythonfmu.enums import Fmi2Status\nfrom hltst_fmu_base import HltstSlave\n"
                      "class A(HltstSlave):\n    pass\n", "a_fmi3")
    assert "from pythonfmu3.enums import Fmi3Status as Fmi2Status" in out
    assert "from hltst_fmu3_base_a_fmi3 import HltstSlave" in out and "class A(HltstSlave, Fmi3Slave):" in out


def _slave(path, version, name, tmp):
    md = read_model_description(str(path))
    d = extract(str(path), str(tmp / f"{name}{version}"))
    cls = FMU3Slave if version == 3 else FMU2Slave
    s = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=name, instanceName=f"{name}{version}")
    s.instantiate()
    if version == 3:
        s.enterInitializationMode(startTime=0.0)
    else:
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
    s.exitInitializationMode()
    return s, md


@pytest.mark.parametrize("name", MODELS)
def test_fmi3_fmu_equals_the_fmi2_fmu_bit_for_bit_and_its_state_round_trips(fmus, fmus3, tmp_path, name):
    """The same model: 600 steps of both versions give the same outputs bit for bit; the FMI 3.0 state, taken,
    serialised, freed and deserialised, replays the same 300 steps."""
    s2, md2 = _slave(fmus[name], 2, name, tmp_path)
    s3, md3 = _slave(fmus3[name], 3, name, tmp_path)
    v2, v3 = vrs(md2), vrs(md3)
    outs = [v.name for v in md2.modelVariables if v.causality == "output"]
    assert outs == [v.name for v in md3.modelVariables if v.causality == "output"]
    keys = list(INPUTS[name])
    rows2, rows3 = [], []
    for k in range(600):
        values = [x * (1.0 + 0.001 * math.sin(k / 50)) for x in INPUTS[name].values()]  # inputs that move
        s2.setReal([v2[n] for n in keys], values)
        s3.setFloat64([v3[n] for n in keys], values)
        s2.doStep(k * 1e-3, 1e-3)
        s3.doStep(k * 1e-3, 1e-3)
        rows2.append(s2.getReal([v2[n] for n in outs]))
        rows3.append(s3.getFloat64([v3[n] for n in outs]))
        if k == 299:
            state = s3.getFMUState()
            data = s3.serializeFMUState(state)
            s3.freeFMUState(state)
            state = s3.deserializeFMUState(data)
    assert np.array_equal(np.array(rows2), np.array(rows3))
    assert len(set(map(tuple, rows3))) > 10   # the outputs moved
    assert s3.getFloat64([v3["time"]]) == [pytest.approx(0.6)]
    s3.setFMUState(state)
    again = []
    for k in range(300, 600):
        values = [x * (1.0 + 0.001 * math.sin(k / 50)) for x in INPUTS[name].values()]
        s3.setFloat64([v3[n] for n in keys], values)
        s3.doStep(k * 1e-3, 1e-3)
        again.append(s3.getFloat64([v3[n] for n in outs]))
    assert again == rows3[300:]
    s3.freeFMUState(state)
    for s in (s2, s3):
        s.terminate()
        s.freeInstance()


def test_master_runs_the_fmi3_system_like_the_fmi2_one_and_rolls_back(fmus, fmus3):
    """The six-instance system of FMI 2.0 FMUs, of FMI 3.0 FMUs, and mixed (the compensator and the table FMI 3.0,
    the cylinders FMI 2.0, in one process): the same values bit for bit; save/restore replays."""
    runs = {}
    for version in (2, 3, "mixed"):
        system = read_ssp(fmus3["HLTST"] if version == 3 else fmus["HLTST"])
        if version == "mixed":
            system.components["compensator"].fmu_path = fmus3["Compensator"]
            system.components["table"].fmu_path = fmus3["SwingTable"]
        m = Master(system, order=ORDER)
        assert [i.fmi for i in m.instances.values()] == ([3, 2, 2, 2, 2, 3] if version == "mixed" else [version] * 6)
        m.initialize()
        m.set_input("compensator", "target_pitch_rad", math.radians(2.0))
        m.set_input("table", "payload_kg", 900.0)
        rows = []
        for _ in range(400):
            m.step()
            rows.append(m.values.copy())
        snap = m.save_state()
        m.run(50)
        ahead = m.values.copy()
        m.restore_state(snap)
        m.run(50)
        assert np.array_equal(m.values, ahead)
        m.free_state(snap)
        runs[version] = (np.array(rows), m.layout)
        m.terminate()
    for version in (3, "mixed"):
        assert runs[2][1] == runs[version][1]
        assert np.array_equal(runs[2][0], runs[version][0])


def test_fmi3_fault_is_an_fmi_error_with_the_message(fmus3):
    from twin.cosim.master import FMIError

    m = Master(read_ssp(fmus3["HLTST"]), order=ORDER)
    m.initialize()
    m.run(3)
    m.set_input("cyl_roll_1", "fault_fail", 1.0)
    with pytest.raises(FMIError, match=r"cyl_roll_1: fmi3DoStep returned fmi3Discard .*injected fault"):
        m.step()
    m.terminate()


@pytest.mark.slow
def test_campaign_gives_the_same_numbers_with_fmi2_and_fmi3(tmp_path):
    """A reduced campaign (identification, fit, validation at 0 and 2500 kg; the numerical analysis left out) run
    with each FMI version: every number of the report and every CSV equal (within 1e-12; in fact bit for bit)."""
    from twin.cli.runs import DEFAULT_CAMPAIGN
    from twin.runner.experiments.run import execute
    from twin.runner.inputs.scenario import load_scenario

    reduced = ["experiment.step_deg=2.5", "experiment.max_deg=2.5", "experiment.runs=3",
               'experiment.controllers=["linear", "compensated"]']
    out = {}
    for v in (2, 3):
        res = execute(load_scenario(DEFAULT_CAMPAIGN, reduced), tmp_path / f"fmi{v}", progress=False, log=False,
                      analysis=False, fmi=v)
        assert res.status == "ok", res.error
        out[v] = res

    def leaves(o, path=""):
        if isinstance(o, dict):
            for k, x in o.items():
                yield from leaves(x, f"{path}/{k}")
        elif isinstance(o, (list, tuple)):
            for i, x in enumerate(o):
                yield from leaves(x, f"{path}/{i}")
        else:
            yield path, o

    a, b = (dict(leaves(out[v].summary)) for v in (2, 3))
    assert a.keys() == b.keys() and len(a) > 50
    for k in a:
        if isinstance(a[k], float):
            assert abs(a[k] - b[k]) <= 1e-12, (k, a[k], b[k])
        else:
            assert a[k] == b[k], k
    for f in ("identification.csv", "validation.csv", "report.json"):
        text2 = (out[2].run_dir / f).read_text()
        assert text2 == (out[3].run_dir / f).read_text().replace(out[3].run_id, out[2].run_id), f


def test_run_and_campaign_take_fmi():
    from twin.cli import build_parser

    for cmd in (["run", "x.toml"], ["campaign"]):
        assert build_parser().parse_args(cmd).fmi == 2
        assert build_parser().parse_args([*cmd, "--fmi", "3"]).fmi == 3
        with pytest.raises(SystemExit):
            build_parser().parse_args([*cmd, "--fmi", "1"])


# -- the C FMI 3.0 host, from an empty environment ---------------------------------------------------------------

@pytest.fixture(scope="module")
def host(tmp_path_factory):
    exe = tmp_path_factory.mktemp("host3") / "fmi3_host"
    subprocess.run(["cc", "-O1", "-Wall", "-Wno-format-truncation", "-I", str(FMI3_HEADERS), "-o", str(exe),
                    str(HOST_SRC), "-ldl"], check=True, capture_output=True, text=True)
    return exe


@pytest.fixture(scope="module")
def unzipped(fmus3, tmp_path_factory):
    base = tmp_path_factory.mktemp("unzipped3")
    out = {}
    for name in MODELS:
        d = base / name
        extract(str(fmus3[name]), str(d))
        if not (d / "binaries" / "x86_64-linux" / f"{name}.pythonfmu.so").exists():
            pytest.skip("the FMUs were built without the native loader (no Python headers at build time)")
        out[name] = (d, read_model_description(str(fmus3[name])))
    return out


def run_host(host, plan, tmp_path, env=None):
    path = tmp_path / "plan.txt"
    path.write_text("\n".join(plan) + "\n")
    return subprocess.run([str(host), str(path)], capture_output=True, text=True, env=env or EMPTY_ENV, timeout=300)


def run_fmpy(plan):
    """The same plan, the same call sequence, through fmpy's FMU3Slave in this (Python) process."""
    fmus, slaves, states, conns, outs, order, lines = {}, {}, {}, [], [], [], []
    k = 0
    for line in plan:
        w = line.split()
        cmd = w[0]
        if cmd == "load":
            fmus[w[1]] = (w[2], w[3])
            lines.append(f"version {w[1]} 3.0")
        elif cmd == "inst":
            d, ident = fmus[w[2]]
            s = FMU3Slave(guid=w[3], unzipDirectory=d, modelIdentifier=ident, instanceName=w[1])
            s.instantiate(loggingOn=False)
            slaves[w[1]] = s
        elif cmd == "enter":
            slaves[w[1]].enterInitializationMode(startTime=0.0)
        elif cmd == "exit":
            slaves[w[1]].exitInitializationMode()
        elif cmd == "real":
            slaves[w[1]].setFloat64([int(w[2])], [float(w[3])])
        elif cmd == "int":
            slaves[w[1]].setInt32([int(w[2])], [int(w[3])])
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
                            slaves[dst].setFloat64([dvr], slaves[src].getFloat64([svr]))
                    slaves[inst].doStep(t, dt)
                k += 1
                lines.append(" ".join(["S", str(k)] + ["%.17g" % slaves[i].getFloat64([vr])[0] for i, vr in outs]))
        elif cmd == "rewind":
            k = int(w[1])
        elif cmd == "save":
            if w[1] in states:
                slaves[w[1]].freeFMUState(states.pop(w[1]))
            states[w[1]] = slaves[w[1]].getFMUState()
        elif cmd == "restore":
            slaves[w[1]].setFMUState(states[w[1]])
        elif cmd == "serialize":
            s = slaves[w[1]]
            data = s.serializeFMUState(states[w[1]])
            s.freeFMUState(states.pop(w[1]))
            states[w[1]] = s.deserializeFMUState(data)
            lines.append(f"serialized {w[1]} {len(data)} bytes")
        elif cmd == "free":
            inst = w[1]
            conns = [c for c in conns if inst not in (c[0], c[2])]
            outs = [o for o in outs if o[0] != inst]
            order = [o for o in order if o != inst]
            s = slaves.pop(inst)
            if inst in states:
                s.freeFMUState(states.pop(inst))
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
    assert got == run_fmpy(plan)   # bit for bit: %.17g round-trips a double
    return got


def init_lines(inst, params=None):
    lines = [f"enter {inst}"]
    for vr, value in (params or {}).items():
        lines.append(f"int {inst} {vr} {value}" if isinstance(value, int) else f"real {inst} {vr} {value!r}")
    return lines + [f"exit {inst}"]


@needs_cc
@pytest.mark.parametrize("name", MODELS)
def test_each_fmi3_fmu_runs_in_an_empty_environment_like_fmpy(host, unzipped, tmp_path, name):
    """1000 steps, state saved, serialised and restored, 500 steps replayed; two instances of the FMU side by side;
    then the same plan by a host that exits without freeing or unloading."""
    d, md = unzipped[name]
    vr = vrs(md)
    params = {vr["mode"]: 2, vr["delta_r4_mm"]: -0.25} if name == "Compensator" else {}
    plan = [f"load f {d} {name}"]
    for i, scale in (("a", 1.0), ("b", 1.001)):
        plan += [f"inst {i} f {md.guid}", *init_lines(i, params)]
        plan += [f"real {i} {vr[k]} {v * scale!r}" for k, v in INPUTS[name].items()]
        plan += [f"step {i}"] + [f"out {i} {v.valueReference}" for v in md.modelVariables if v.causality == "output"]
    plan += ["run 1000 0.001", "save a", "serialize a", "run 500 0.001", "restore a", "rewind 1000",
             "run 500 0.001"]
    for tail in (["free a", "free b", "unload f"], []):
        lines = same_as_fmpy(run_host(host, plan + tail, tmp_path), plan + tail)
        rows = [line.split() for line in lines if line.startswith("S ")]
        n_out = len([v for v in md.modelVariables if v.causality == "output"])
        assert len(rows) == 2000
        assert [r[2:2 + n_out] for r in rows[1000:1500]] == [r[2:2 + n_out] for r in rows[1500:]]   # a replays
        assert [r[2:2 + n_out] for r in rows] != [r[2 + n_out:] for r in rows]   # two instances, two inputs
        assert lines[0] == "version f 3.0"


@needs_cc
def test_fmi3_hltst_ssp_six_instances_like_fmpy(host, fmus3, unzipped, tmp_path):
    system = read_ssp(fmus3["HLTST"])
    mds = {name: unzipped[name][1] for name in MODELS}
    plan = [f"load {name} {unzipped[name][0]} {name}" for name in MODELS]
    model_of = {}
    for comp in system.components.values():
        model = read_model_description(str(comp.fmu_path)).coSimulation.modelIdentifier
        model_of[comp.name] = mds[model]
        plan.append(f"inst {comp.name} {model} {mds[model].guid}")
        plan += init_lines(comp.name, {vrs(mds[model])[k]: v for k, v in comp.parameters.items()})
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
    plan += ["run 1000 0.001"] + [f"free {inst}" for inst in ORDER] + [f"unload {name}" for name in MODELS]
    assert len(system.connections) == 24
    lines = same_as_fmpy(run_host(host, plan, tmp_path), plan)
    rows = [line.split() for line in lines if line.startswith("S ")]
    assert len(rows) == 1000
    assert math.degrees(float(rows[-1][2])) == pytest.approx(2.0, abs=0.2)   # the table moved to the target


@needs_cc
def test_fmi3_unload_reload_cycles(host, unzipped, tmp_path):
    cd, cmd = unzipped["HydraulicCylinder"]
    td, tmd = unzipped["SwingTable"]
    cvr, tvr = vrs(cmd), vrs(tmd)
    plan = []
    for cycle in range(3):   # load → instantiate → run → free → dlclose, three times
        plan += [f"load cyl {cd} HydraulicCylinder", f"inst c{cycle} cyl {cmd.guid}", *init_lines(f"c{cycle}"),
                 f"real c{cycle} {cvr['length_cmd_mm']} {185.0 + cycle!r}", f"step c{cycle}",
                 f"out c{cycle} {cvr['length_mm']}", "run 50 0.001", f"free c{cycle}", "unload cyl"]
    plan += [f"load tab {td} SwingTable", f"load cyl {cd} HydraulicCylinder", f"inst t tab {tmd.guid}",
             f"inst a cyl {cmd.guid}", *init_lines("t"), *init_lines("a"), f"real a {cvr['length_cmd_mm']} 192.0",
             f"conn a {cvr['length_mm']} t {tvr['len_pitch_side1_mm']}", "step a", "step t",
             f"out t {tvr['pitch_rad']}", f"out a {cvr['length_mm']}", "run 100 0.001",
             "free t", "unload tab", "run 100 0.001",   # the table's FMU is gone; the cylinder keeps stepping
             "free a", "unload cyl"]
    lines = same_as_fmpy(run_host(host, plan, tmp_path), plan)
    assert lines.count("unloaded cyl") == 4 and lines[-1] == "done"


@needs_cc
def test_fmi3_missing_python_is_one_clear_message_and_a_null_instance(host, unzipped, tmp_path):
    d, md = unzipped["HydraulicCylinder"]
    plan = [f"load f {d} HydraulicCylinder", f"inst i f {md.guid}"]
    proc = run_host(host, plan, tmp_path, env={**EMPTY_ENV, "HLTST_FMU_PYTHON": "/no/such/python3"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout.splitlines()
    assert out[0] == "version f 3.0"   # fmi3GetVersion needs no Python
    logs = [line for line in out if line.startswith("LOG ")]
    assert len(logs) == 1, out
    assert logs[0].startswith("LOG i 3 logStatusError: HydraulicCylinder: no usable Python runtime")
    assert "HLTST_FMU_PYTHON /no/such/python3: No such file or directory" in logs[0]
    assert "Fix: set HLTST_FMU_PYTHON=/path/to/python" in logs[0]
    assert "NULL i" in out and out[-1] == "done"
    # the recorded interpreter (and python3 on PATH) without the override: it runs
    plan += [f"inst j f {md.guid}", *init_lines("j"), "step j", f"out j {vrs(md)['length_mm']}", "run 20 0.001",
             "free j"]
    proc = run_host(host, plan[:1] + plan[2:], tmp_path, env={"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin"})
    same_as_fmpy(proc, plan[:1] + plan[2:])


@needs_cc
def test_fmi3_fmus_instantiated_at_once_from_threads(unzipped, tmp_path):
    """Three FMI 3.0 FMUs (three copies of the loader) instantiated at the same moment from three threads: Python
    is started once, every instance runs 1000 steps, the host exits with status 0 (repeated)."""
    exe = tmp_path / "parallel_host3"
    subprocess.run(["cc", "-O1", "-Wall", "-I", str(FMI3_HEADERS), "-o", str(exe),
                    str(ROOT / "tests" / "native_host" / "parallel_host3.c"), "-ldl", "-lpthread"],
                   check=True, capture_output=True, text=True)
    args = [str(x) for name in MODELS for x in (unzipped[name][0], name, unzipped[name][1].guid)]
    for _ in range(3):
        proc = subprocess.run([str(exe), *args], capture_output=True, text=True, env=EMPTY_ENV, timeout=300)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert sorted(proc.stdout.split("\n")[:-1]) == sorted(f"{name} ok" for name in MODELS)


# -- portable FMI 3.0 state (issue 23): a fresh instance, in this process or a new one, resumes bit for bit ----------

def state_params(name, vr):
    """Parameters away from their defaults, so that a restore that dropped them would show (the noise too)."""
    if name == "Compensator":
        return {vr["mode"]: 2, vr["delta_r4_mm"]: -0.25, vr["delta_r5_mm"]: 0.4}
    if name == "SwingTable":
        return {vr["incl_noise_deg"]: 0.01, vr["seed"]: 7, vr["delta_pitch_side1_mm"]: 0.3}
    return {vr["bore_mm"]: 50.0, vr["supply_pressure_Pa"]: 12e6}


def state_io(md, name, inst="i", with_inputs=True):
    vr = vrs(md)
    lines = [f"real {inst} {vr[k]} {v!r}" for k, v in INPUTS[name].items()] if with_inputs else []
    return lines + [f"step {inst}"] + [f"out {inst} {v.valueReference}" for v in md.modelVariables
                                       if v.causality == "output"]


def host_rows(proc):
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return [line for line in proc.stdout.splitlines() if line.startswith("S ")]


@needs_cc
@pytest.mark.parametrize("name", MODELS)
def test_fmi3_state_file_resumes_in_a_new_process_bit_for_bit(host, unzipped, tmp_path, name):
    """From an empty environment: run to 0.5 s, serialise the state to a file, end the process; a new process
    creates a fresh instance, restores the file (no initialisation, or one with other parameters and inputs: the
    state's replace them) and runs to 1 s: every output equals the uninterrupted run's (%.17g text)."""
    d, md = unzipped[name]
    vr = vrs(md)
    head = [f"load f {d} {name}", f"inst i f {md.guid}"]
    init = init_lines("i", state_params(name, vr))
    full = host_rows(run_host(host, head + init + state_io(md, name) + ["run 1000 0.001"], tmp_path))
    state = tmp_path / "state.bin"
    saved = run_host(host, head + init + state_io(md, name) + ["run 500 0.001", f"savefile i {state}", "free i",
                                                               "unload f"], tmp_path)
    assert host_rows(saved) == full[:500] and f"savefile i {state.stat().st_size} bytes" in saved.stdout
    assert state.read_bytes().startswith(f"HLTST-FMU-STATE 1 {md.guid} ".encode())
    other = {k: (0 if isinstance(v, int) else v * 1.1) for k, v in state_params(name, vr).items()}
    for pre in ([], init_lines("i", other) + [f"real i {vr[k]} {v * 0.9!r}" for k, v in INPUTS[name].items()]):
        plan = head + pre + [f"loadfile i {state}"] + state_io(md, name, with_inputs=False)
        resumed = run_host(host, plan + ["rewind 500", "run 500 0.001", "free i", "unload f"], tmp_path)
        assert host_rows(resumed) == full[500:]
        assert not [line for line in resumed.stdout.splitlines() if line.startswith("LOG ")]
    if name != "Compensator":   # a static map of parameters and inputs: the non-default parameters must come along
        assert full[500].split()[2:] != full[-1].split()[2:]   # the second half moves (not a resting model)


@needs_cc
def test_fmi3_state_of_another_fmu_build_or_damaged_bytes_is_refused(host, fmus, unzipped, tmp_path):
    """fmi3DeserializeFMUState refuses another FMU's state, the FMI 2.0 FMU's state of the same model (another
    build), damaged bytes and a foreign pointer with fmi3Error (3) and a logged message; the instance goes on as if
    nothing had been tried."""
    from test_fmu_state import corrupt

    files = {}
    for name in ("HydraulicCylinder", "SwingTable"):
        d, md = unzipped[name]
        files[name] = tmp_path / f"{name}.bin"
        run = [f"load f {d} {name}", f"inst i f {md.guid}", *init_lines("i"), *state_io(md, name), "run 20 0.001",
               f"savefile i {files[name]}"]
        host_rows(run_host(host, run, tmp_path))
    table = files.pop("SwingTable")
    md2 = read_model_description(str(fmus["SwingTable"]))
    s2 = FMU2Slave(guid=md2.guid, unzipDirectory=extract(str(fmus["SwingTable"]), str(tmp_path / "st2")),
                   modelIdentifier="SwingTable", instanceName="st2")
    s2.instantiate()
    s2.setupExperiment(startTime=0.0)
    s2.enterInitializationMode()
    s2.exitInitializationMode()
    s2.doStep(0.0, 1e-3)
    st = s2.getFMUstate()
    files["fmi2"] = tmp_path / "fmi2.bin"
    files["fmi2"].write_bytes(bytes(s2.serializeFMUstate(st)))
    s2.freeFMUstate(st)
    s2.terminate()
    s2.freeInstance()
    for what in ("truncated", "flipped", "format", "guid", "garbage"):
        files[what] = tmp_path / f"{what}.bin"
        files[what].write_bytes(corrupt(table.read_bytes(), what))
    d, md = unzipped["SwingTable"]
    cd, cmd = unzipped["Compensator"]
    base = [f"load f {d} SwingTable", f"inst i f {md.guid}", *init_lines("i"), *state_io(md, "SwingTable"),
            "run 20 0.001"]
    tries = [f"tryload i {path}" for path in files.values()]
    tries += [f"load g {cd} Compensator", f"inst c g {cmd.guid}", *init_lines("c"), "save c", "tryset i c"]
    proc = run_host(host, base + tries + ["run 30 0.001", "free i", "free c"], tmp_path)
    out = proc.stdout
    assert proc.returncode == 0, (proc.returncode, out[-3000:], proc.stderr[-3000:])
    assert out.count("tryload i status 3") == len(files) and "tryset i status 3" in out
    errors = [line for line in out.splitlines() if line.startswith("LOG i 3 logStatusError: i: ")]
    expected = ["fmi3DeserializeFMUState: state of another FMU or build: its GUID is "
                + unzipped["HydraulicCylinder"][1].guid,
                f"state of another FMU or build: its GUID is {md2.guid}, this instance's is {md.guid}",
                "the state is truncated or corrupted", "the state is truncated or corrupted",
                "state format 99, this FMU reads format 1",
                "state of another FMU or build: its GUID is {00000000-0000-5000-8000-000000000000}",
                "not a state of an hltst-twin FMU", "fmi3SetFMUState: not a state of this FMU"]
    assert len(errors) == len(expected), errors
    for line, text in zip(errors, expected):
        assert text in line, (line, text)
    clean = run_host(host, base + ["run 30 0.001"], tmp_path)
    assert host_rows(proc) == host_rows(clean)


def fmu3_slave(path, inst, messages):
    md = read_model_description(str(path))
    d = extract(str(path), unpacked_folder())
    s = FMU3Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=inst)
    s.instantiate(logMessage=lambda env, status, cat, msg: messages.append((status, msg.decode())))
    return s, md


@needs_cc   # the refusal at fmi3DeserializeFMUState is the native loader's
@pytest.mark.parametrize("name", MODELS)
def test_fmpy_fmi3_serialised_state_resumes_in_a_fresh_instance(fmus3, name):
    """fmpy (the host's Python runs the FMU): a state serialised by one instance, deserialised into a fresh one
    (not initialised, default parameters and inputs), continues bit for bit; another FMU refuses it."""
    import struct

    msgs_a, msgs_b, msgs_c = [], [], []
    a, md = fmu3_slave(fmus3[name], "a", msgs_a)
    vr = vrs(md)
    outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
    a.enterInitializationMode(startTime=0.0)
    for k, v in state_params(name, vr).items():
        (a.setInt32 if isinstance(v, int) else a.setFloat64)([k], [v])
    a.exitInitializationMode()
    a.setFloat64([vr[k] for k in INPUTS[name]], list(INPUTS[name].values()))
    for k in range(300):
        a.doStep(k * 1e-3, 1e-3)
    state = a.getFMUState()
    saved_time = a.getFloat64([vr["time"]])
    data = a.serializeFMUState(state)
    a.freeFMUState(state)
    ref = []
    for k in range(300, 600):
        a.doStep(k * 1e-3, 1e-3)
        ref.append(struct.pack(f"{len(outs)}d", *a.getFloat64(outs)))
    b, _ = fmu3_slave(fmus3[name], "b", msgs_b)
    state = b.deserializeFMUState(data)
    b.setFMUState(state)
    b.freeFMUState(state)
    assert b.getFloat64([vr["time"]]) == saved_time != [0.0]   # the independent variable came with the state
    got = []
    for k in range(300, 600):
        b.doStep(k * 1e-3, 1e-3)
        got.append(struct.pack(f"{len(outs)}d", *b.getFloat64(outs)))
    assert got == ref and (name == "Compensator" or ref[0] != ref[-1])   # the Compensator is a static map
    assert not [m for m in msgs_a + msgs_b if m[0] >= 3]
    other = "Compensator" if name != "Compensator" else "SwingTable"
    c, _ = fmu3_slave(fmus3[other], "c", msgs_c)
    with pytest.raises(Exception, match="fmi3DeserializeFMUState"):
        c.deserializeFMUState(data)
    assert any(status == 3 and "another FMU or build" in text for status, text in msgs_c), msgs_c
    for s in (a, b, c):
        s.terminate()
        s.freeInstance()


# -- the FMI 3.0 win64 binary: the loader's FMI 3.0 variant cross-compiled with MinGW-w64 -------------------------

def fmi3_function_names():
    """Every function of the FMI 3.0 standard, read from the vendored fmi3Functions.h (v3.0.2)."""
    import re

    text = (FMI3_HEADERS / "fmi3Functions.h").read_text()
    return set(re.findall(r"^#define (fmi3\w+)\s+fmi3FullName\(\1\)", text, re.M))


@pytest.mark.skipif(None in (shutil.which("x86_64-w64-mingw32-gcc"), shutil.which("x86_64-w64-mingw32-objdump")),
                    reason="no MinGW-w64 cross toolchain (Debian: gcc-mingw-w64-x86-64): the FMI 3.0 FMUs keep "
                           "pythonfmu3's DLL")
@pytest.mark.parametrize("name", MODELS)
def test_fmi3_win64_dll_is_the_loader_exporting_every_fmi3_function(fmus3, tmp_path, name):
    from test_win64_loader import pe_tables

    every = fmi3_function_names()
    assert len(every) == 75
    plat = "binaries/x86_64-windows"
    with zipfile.ZipFile(fmus3[name]) as z:
        assert {f"{plat}/{name}.dll", f"{plat}/{name}.pythonfmu.dll"} <= set(z.namelist())
        z.extract(f"{plat}/{name}.dll", tmp_path)
        z.extract(f"{plat}/{name}.pythonfmu.dll", tmp_path)
    fmt, exports, imports = pe_tables(tmp_path / plat / f"{name}.dll")
    assert fmt == "pei-x86-64"
    assert exports == every, (sorted(every - exports), sorted(exports - every))
    assert {d.lower() for d in imports} == {"kernel32.dll", "msvcrt.dll"}   # no Python DLL, no MinGW runtime DLL
    fmt, exports, imports = pe_tables(tmp_path / plat / f"{name}.pythonfmu.dll")
    assert fmt == "pei-x86-64" and every <= exports and "python3.dll" in {d.lower() for d in imports}


@needs_cc   # the state wrapper is the native loader's
def test_fmi3_get_state_into_an_existing_state_overwrites_it_and_foreign_pointers_are_refused(fmus3):
    """fmi3GetFMUState with a non-NULL *FMUState overwrites that state (same pointer); pointers the FMU did not hand
    out are refused by set, size, serialise and free with fmi3Error and a message, never dereferenced."""
    from ctypes import byref, c_size_t, c_ubyte, c_void_p

    from test_fmu_state import status_of

    messages = []
    s, md = fmu3_slave(fmus3["HydraulicCylinder"], "o", messages)
    vr = vrs(md)
    s.enterInitializationMode(startTime=0.0)
    s.exitInitializationMode()
    s.setFloat64([vr["length_cmd_mm"]], [195.0])
    state = c_void_p()
    assert s.fmi3GetFMUState(s.component, byref(state)) == 0
    first = state.value
    for k in range(50):
        s.doStep(k * 1e-3, 1e-3)
    at_50 = s.getFloat64([vr["length_mm"], vr["velocity_mm_s"], vr["time"]])
    assert s.fmi3GetFMUState(s.component, byref(state)) == 0 and state.value == first   # overwritten in place
    for k in range(50, 80):
        s.doStep(k * 1e-3, 1e-3)
    s.setFMUState(state)
    assert s.getFloat64([vr["length_mm"], vr["velocity_mm_s"], vr["time"]]) == at_50
    s.freeFMUState(state)
    foreign = c_void_p(id(messages))   # a valid address that is no state of this FMU
    size = c_size_t()
    buf = (c_ubyte * 16)()
    assert status_of(s.fmi3SetFMUState, s.component, foreign) == 3
    assert status_of(s.fmi3SerializedFMUStateSize, s.component, foreign, byref(size)) == 3
    assert status_of(s.fmi3SerializeFMUState, s.component, foreign, buf, 16) == 3
    assert status_of(s.fmi3FreeFMUState, s.component, byref(foreign)) == 3
    assert status_of(s.fmi3GetFMUState, s.component, byref(foreign)) == 3   # "overwrite" a foreign pointer
    assert sum("not a state of this FMU" in text or "not created by this FMU" in text
               for status, text in messages if status == 3) == 5
    s.doStep(80e-3, 1e-3)   # the instance is unharmed
    s.terminate()
    s.freeInstance()


def test_a_log_of_the_fmi3_fmus_is_audited_against_the_fmi3_build(tmp_path):
    """The audit re-executes the attached FMI 3.0 FMUs and checks they are what this twin builds with --fmi 3
    (not the FMI 2.0 build, which would differ in every byte)."""
    proc = run_twin("run", ROOT / "scenarios" / "trajectory_demo.toml", "--fmi", "3", "--out", tmp_path, "--json",
                    "--set", "experiment.points=[[0.0, 1.0, -1.0], [0.6, -0.5, 0.5]]", check_code=0)
    log = next(tmp_path.glob("*/*.mcap"))
    audit = json.loads(run_twin("audit", log, "--json", check_code=0).stdout)
    assert audit["ok"] and audit["provenance"]["ok"] is True, audit["provenance"]
    assert json.loads(proc.stdout)["status"] == "ok"
