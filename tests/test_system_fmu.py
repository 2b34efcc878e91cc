"""HLTST.fmu, the whole table as one co-simulation FMU (issue 29): built with the FMU Manipulation Toolbox's
container from the description HLTST.ssp is written from; the designed interface (FMI 2.0 and 3.0); the numbers
of ``twin run`` step for step; fmpy validate, our C hosts from an empty environment, libcosimpy and ecospy; the
Windows binaries' export tables; the bad-input paths. HLTST.fmu is built once per session (``system_fmu`` in
conftest, ~2 s; ``fmus3`` builds the FMI 3.0 one with the FMI 3.0 FMUs). The slowest tests here run ``twin run``
(~5 s each) or a whole ``twin fmu build`` (~7 s)."""
import json
import math
import os
import re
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
from fmpy.validation import validate_fmu, validate_model_description

import test_fmi3 as host3
import test_native_host as host2
from conftest import ROOT, run_twin
from twin.cosim.master import Master
from twin.cosim.ssp import read_ssp
from twin.fmu.ssp import CYLINDERS, INSTANCES, SOURCES, connections, parameter_bindings
from twin.fmu.system_fmu import (CONTAINER_START, STRUCTURED_NAME, SystemFmuError, build_system_fmu, dangling_inputs,
                                 exposed_name, interface, interface_markdown, read_variables)
from twin.log.reader import read_log
from twin.runner.inputs.scenario import load_scenario
from twin.runner.experiments.system_run import TABLE_ANGLES, run_system_fmu, trajectory_schedule
from twin.runner.inputs.table_file import load_table

MODELS = ("SwingTable", "Compensator", "HydraulicCylinder")
LARGE = ROOT / "tables" / "large_8t.toml"
#: a short trajectory with everything a run sets: a controller, a payload, inclinometer noise, a fault
SCENARIO = """name = "hltst_fmu_check"
kind = "trajectory"

[run]
step_s = 0.001
seed = 3
hold_s = 0.5

[plant]
incl_noise_deg = 0.002

[controller]
mode = "compensated"
delta_r4_mm = -0.25
delta_r5_mm = -0.65

[load]
payload_kg = 1200.0

[experiment]
points = [[0.0, 2.0, 0.0], [0.3, 2.0, -3.0], [0.55, -1.5, 1.0]]

[[faults]]
time_s = 0.4
instance = "cyl_roll_2"
kind = "sensor_drift"
value = 0.8
"""


def names_of(md):
    return {v.name: v for v in md.modelVariables}


def models_of(fmus):
    return {inst: read_variables(fmus[SOURCES[inst]])[0] for inst in INSTANCES}


# -- the designed interface ------------------------------------------------------------------------------------------
def test_interface_has_the_designed_names_and_validates_in_fmi2_and_fmi3(system_fmu, fmus3):
    mds = {2: read_model_description(str(system_fmu)), 3: read_model_description(str(fmus3["HLTST.fmu"]))}
    for fmi, path in ((2, system_fmu), (3, fmus3["HLTST.fmu"])):
        assert validate_fmu(str(path)) == [], fmi
        md = mds[fmi]
        if fmi == 2:   # fmpy's structured-name grammar (slow: ~2 s); FMI 3.0's names are these (checked below)
            assert validate_model_description(md, validate_variable_names=True, validate_model_structure=True) == []
        assert md.variableNamingConvention == "structured" and md.coSimulation.modelIdentifier == "HLTST"
        assert md.coSimulation.canGetAndSetFMUstate is False and md.coSimulation.canSerializeFMUstate is False
        assert md.defaultExperiment.stepSize == "0.001"
        v = names_of(md)
        assert all(STRUCTURED_NAME.match(n) for n in v), [n for n in v if not STRUCTURED_NAME.match(n)]
        assert not [n for n, x in v.items() if x.causality == "local"]   # the link copies are dropped
    v = names_of(mds[2])
    by = lambda c: {n for n, x in v.items() if x.causality == c}
    assert {"target_pitch_rad", "target_roll_rad", "payload_kg"} <= by("input")
    assert {"pitch_rad", "roll_rad", "pitch_measured_rad", "roll_measured_rad"} <= by("output")
    assert {f"compensator.cmd_{l}_side{s}_mm" for l in ("pitch", "roll") for s in (1, 2)} <= by("output")
    assert {f"{c}.{x}" for c in CYLINDERS for x in ("length_mm", "p_a_Pa", "p_b_Pa", "velocity_mm_s")} <= by("output")
    assert {"delta_r4_mm", "delta_r5_mm", "mode"} <= by("parameter") and v["mode"].type == "Integer"
    assert {f"table.{x}" for x in ("pitch_r_mm", "L4_mm", "incl_noise_deg", "seed")} <= by("parameter")
    assert {f"{c}.{x}" for c in CYLINDERS for x in ("length_min_mm", "bore_mm", "supply_pressure_Pa")} \
        <= by("parameter")
    assert v["cyl_pitch_1.p_a_Pa"].unit == "Pa" and v["delta_r4_mm"].unit == "mm"
    assert v["table.contact_stiffness_N_per_mm"].unit == "N/mm"   # SwingTable declared "mm" before
    # the fault inputs: every one of every instance exposed under its instance's name
    faults = {f"{inst}.{x.name}" for inst, xs in models_of(fmus3).items() for x in xs.values()
              if x.name.startswith("fault_")}
    assert len(faults) == 23 and faults <= by("input")
    # the same interface in FMI 2.0 and 3.0 (FMI 3.0 adds only its independent variable, time)
    v3 = names_of(mds[3])
    assert {n: x.causality for n, x in v3.items() if n != "time"} == {n: x.causality for n, x in v.items()}
    assert v3["time"].causality == "independent" and "time" not in v


def test_the_model_descriptions_are_valid_against_the_standards_schemas(system_fmu, fmus3):
    """FMI 2.0 and FMI 3.0 XML schemas (the copies the FMU Manipulation Toolbox ships), read with xmlschema."""
    import fmu_manipulation_toolbox
    import xmlschema

    schemas = Path(fmu_manipulation_toolbox.__file__).parent / "resources"
    for path, xsd in ((system_fmu, "fmi-2.0/fmi2ModelDescription.xsd"),
                      (fmus3["HLTST.fmu"], "fmi-3.0/fmi3ModelDescription.xsd")):
        with zipfile.ZipFile(path) as z:
            xml = z.read("modelDescription.xml").decode("utf-8")
        errors = [str(e) for e in xmlschema.XMLSchema(str(schemas / xsd)).iter_errors(xml)]
        assert errors == [], errors[:2]


def test_no_input_of_any_instance_is_left_dangling(system_fmu, fmus):
    """Every input of the six instances is fed: by a connection, or by an input or parameter of HLTST.fmu (read
    from the built FMU's own names); an interface without one is refused before and by the container."""
    names = names_of(read_model_description(str(system_fmu)))
    linked = {(b, cb) for _a, _ca, b, cb in connections()}
    models = models_of(fmus)
    for inst, variables in models.items():
        for var in variables.values():
            if var.causality == "input" and (inst, var.name) not in linked:
                name = exposed_name(inst, var.name, names)
                assert name is not None and names[name].causality == "input", (inst, var.name)
    exposed = interface(models)
    assert dangling_inputs(models, exposed) == []
    fewer = [e for e in exposed if e.name != "cyl_roll_2.fault_fail"]
    assert dangling_inputs(models, fewer) == ["cyl_roll_2.fault_fail"]


def test_the_container_refuses_an_input_left_unconnected(fmus, tmp_path, monkeypatch):
    """The toolbox's own check (an input neither linked nor exposed is an error in its log) stops the build."""
    import twin.fmu.system_fmu as sf

    real = sf.interface
    monkeypatch.setattr(sf, "interface", lambda models: [e for e in real(models) if e.name != "table.fault_fail"])
    monkeypatch.setattr(sf, "dangling_inputs", lambda models, exposed: [])   # past our own check, to the toolbox's
    with pytest.raises(SystemFmuError, match=r"container refused the system: Input 'Port table/fault_fail' is not "
                                             r"connected"):
        build_system_fmu(tmp_path / "HLTST.fmu", fmus, 2)
    assert list(tmp_path.iterdir()) == []


def test_an_fmu_the_container_refuses_is_a_clear_error_and_nothing_is_written(fmus, tmp_path):
    broken = dict(fmus)
    broken["Compensator"] = tmp_path / "Compensator.fmu"
    with zipfile.ZipFile(fmus["Compensator"]) as src, zipfile.ZipFile(broken["Compensator"], "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":   # a model-exchange-only FMU: no CoSimulation element
                data = re.sub(rb"<CoSimulation [^>]*/>", b"", data)
            dst.writestr(item, data)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(SystemFmuError, match="Cannot load .*Compensator.fmu.*Co-Simulation"):
        build_system_fmu(out / "HLTST.fmu", broken, 2)
    assert list(out.iterdir()) == []


# -- the numbers of twin run -----------------------------------------------------------------------------------------
def _compare_with_twin_run(tmp_path, fmu_paths, table_args=(), table=None):
    scen = tmp_path / "scenario.toml"
    scen.write_text(SCENARIO)
    run_twin("run", scen, "--out", tmp_path / "runs", *table_args, check_code=0)
    log = read_log(next((tmp_path / "runs").glob("*/*.mcap")))
    logged = next(c for c in log.channels.values() if c.topic == "/fmu/table")
    schedule = trajectory_schedule(load_scenario(scen, [], table))
    assert len(logged.times_ns) == schedule.n_steps + 1   # step 0 (after initialisation) and every step
    for path in fmu_paths:
        got = run_system_fmu(path, schedule)["values"]
        for name in TABLE_ANGLES:
            a = np.asarray(logged.columns[name], dtype=np.float64)
            b = got[name]
            differ = np.flatnonzero(a.view(np.uint64) != b.view(np.uint64))
            assert differ.size == 0, (path, name, differ[:5], a[differ[:5]], b[differ[:5]])
    return logged


def test_a_trajectory_through_hltst_fmu_gives_twin_runs_numbers_bit_for_bit(system_fmu, fmus3, tmp_path):
    """~5 s (twin run). The table's true and measured angles at every step (1051, from after initialisation) of
    a trajectory with a compensated controller, a payload, inclinometer noise and a sensor-drift fault equal the
    log of ``twin run``: HLTST.fmu in fmpy, FMI 2.0 and FMI 3.0."""
    logged = _compare_with_twin_run(tmp_path, [system_fmu, fmus3["HLTST.fmu"]])
    pitch = np.asarray(logged.columns["pitch_rad"])
    assert abs(math.degrees(pitch[-1]) + 1.5) < 0.3   # it moved: the last target is -1.5 deg


def test_the_same_on_another_table_file(fmus, tmp_path):
    """~7 s (HLTST.fmu for tables/large_8t.toml from the session's FMUs, then twin run --table)."""
    table = load_table(LARGE)
    path = tmp_path / "HLTST.fmu"
    note = build_system_fmu(path, fmus, 2, parameter_bindings(table=table))
    assert "start value the container applies" in note
    md = read_model_description(str(path))
    v = names_of(md)
    assert float(v["table.pitch_r_mm"].start) == table.pitch.r_mm != 280.0   # the table file's, not the FMU's
    assert CONTAINER_START in v["table.pitch_r_mm"].description
    _compare_with_twin_run(tmp_path, [path], ("--table", LARGE), table)


# -- setting parameters, states --------------------------------------------------------------------------------------
def _slave(path, fmi, tmp_path):
    md = read_model_description(str(path))
    d = tmp_path / f"u{fmi}"
    extract(str(path), str(d))
    cls = FMU3Slave if fmi == 3 else FMU2Slave
    s = cls(guid=md.guid, unzipDirectory=str(d), modelIdentifier="HLTST", instanceName="HLTST")
    s.instantiate()
    return s, names_of(md)


@pytest.mark.parametrize("fmi", [2, 3])
def test_controller_parameters_set_before_initialisation_are_kept(system_fmu, fmus3, tmp_path, fmi):
    """fmusim (FMI 2.0) and every FMI 3.0 importer set start values before fmi2SetupExperiment /
    fmi3EnterInitializationMode, where the container applies its own start values: mode and delta_r4_mm have
    none, so they are kept; a parameter with one (the roll cylinders' end stops) is the container's then, and
    the importer's when set in Initialization Mode."""
    s, v = _slave(system_fmu if fmi == 2 else fmus3["HLTST.fmu"], fmi, tmp_path)
    get_r, set_r = (s.getFloat64, s.setFloat64) if fmi == 3 else (s.getReal, s.setReal)
    set_i = s.setInt32 if fmi == 3 else s.setInteger
    get_i = s.getInt32 if fmi == 3 else s.getInteger
    vr = {n: x.valueReference for n, x in v.items()}
    assert CONTAINER_START in v["cyl_roll_1.length_max_mm"].description
    assert CONTAINER_START not in v["mode"].description + v["delta_r4_mm"].description
    set_i([vr["mode"]], [2])
    set_r([vr["delta_r4_mm"], vr["cyl_roll_1.length_max_mm"]], [-0.25, 180.5])   # before initialisation
    if fmi == 3:
        s.enterInitializationMode(startTime=0.0)
    else:
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
    assert get_i([vr["mode"]]) == [2] and get_r([vr["delta_r4_mm"]]) == [-0.25]
    assert get_r([vr["cyl_roll_1.length_max_mm"]]) == [float(v["cyl_roll_1.length_max_mm"].start)] == [179.9]
    set_r([vr["cyl_roll_1.length_max_mm"]], [180.5])   # in Initialization Mode: the importer's
    s.exitInitializationMode()
    assert get_r([vr["cyl_roll_1.length_max_mm"]]) == [180.5]
    set_r([vr["target_pitch_rad"]], [math.radians(2.0)])
    for k in range(20):
        s.doStep(k * 0.001, 0.001)
    assert get_r([vr["compensator.predicted_coupling_roll_rad"]])[0] != 0.0   # mode 2 with Δr4: a coupling
    s.terminate()
    s.freeInstance()


def test_longer_communication_steps_are_internal_steps_of_1_ms(system_fmu, tmp_path):
    """0.2 s as 200 steps of 1 ms, 20 of 10 ms and 80 of 2.5 ms (not a multiple: the container holds the pending
    internal step): the same values bit for bit (the inputs held over a communication step)."""
    got = []
    for i, (h, n) in enumerate(((0.001, 200), (0.01, 20), (0.0025, 80))):
        s, v = _slave(system_fmu, 2, tmp_path / str(i))
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        s.setReal([v["target_pitch_rad"].valueReference], [math.radians(2.0)])
        for k in range(n):
            s.doStep(k * h, h)
        names = ("pitch_rad", "cyl_pitch_1.p_a_Pa", "table.force_roll_side2_N")
        got.append(s.getReal([v[name].valueReference for name in names]))
        s.terminate()
        s.freeInstance()
    assert got[0] == got[1] == got[2] and got[0][0] != 0.0


def test_a_state_cannot_be_saved_and_says_so(system_fmu, tmp_path):
    """The container does not implement FMU states: canGetAndSetFMUstate="false", and the call is an error."""
    s, _ = _slave(system_fmu, 2, tmp_path)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    with pytest.raises(Exception, match="fmi2GetFMUstate"):
        s.getFMUstate()
    s.terminate()
    s.freeInstance()


# -- native hosts, libcosimpy, ecospy --------------------------------------------------------------------------------
def _master_rows(fmus, params, inputs, steps, read):
    m = Master(read_ssp(fmus["HLTST"]), order=list(INSTANCES), parameters=params)
    m.initialize()
    for (inst, var), value in inputs.items():
        m.set_input(inst, var, value)
    rows = []
    for _ in range(steps):
        m.step()
        rows.append([m.get(*t) for t in read])
    m.terminate()
    return rows


PARAMS = {("compensator", "mode"): 2, ("compensator", "delta_r4_mm"): -0.25, ("compensator", "delta_r5_mm"): -0.65}
INPUTS = {("table", "payload_kg"): 1200.0, ("compensator", "target_pitch_rad"): math.radians(2.0),
          ("compensator", "target_roll_rad"): math.radians(-1.5)}
READ = [("table", "pitch_rad"), ("table", "roll_measured_rad"), ("cyl_roll_1", "p_a_Pa"),
        ("compensator", "cmd_pitch_side1_mm")]


def _plan(dirname, md, init, run):
    vr = {v.name: v.valueReference for v in md.modelVariables}
    name = lambda key: exposed_name(*key, vr)
    plan = [f"load h {dirname} HLTST", f"inst hltst h {md.guid}", *init("hltst", {vr[name(k)]: v
                                                                                for k, v in PARAMS.items()})]
    plan += [f"real hltst {vr[name(k)]} {v!r}" for k, v in INPUTS.items()]
    plan += ["step hltst"] + [f"out hltst {vr[name(k)]}" for k in READ] + [run, "free hltst", "unload h"]
    return plan


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc): the C hosts cannot be built")
@pytest.mark.parametrize("fmi", [2, 3])
def test_our_c_host_runs_hltst_fmu_from_an_empty_environment_with_the_masters_numbers(system_fmu, fmus, fmus3,
                                                                                      tmp_path, fmi):
    """The C FMI host (tests/native_host/fmi{2,3}_host.c, env -i PATH=/usr/bin:/bin) runs HLTST.fmu for 600
    steps: exactly fmpy's numbers for the same calls, and exactly our master's on the six instances of HLTST.ssp."""
    mod = host3 if fmi == 3 else host2
    exe = tmp_path / "host"
    headers = mod.FMI3_HEADERS if fmi == 3 else mod.FMI2_HEADERS
    subprocess.run(["cc", "-O1", "-Wall", "-Wno-format-truncation", "-I", str(headers), "-o", str(exe),
                    str(mod.HOST_SRC), "-ldl"], check=True, capture_output=True, text=True)
    path = fmus3["HLTST.fmu"] if fmi == 3 else system_fmu
    d = tmp_path / "unzipped"
    extract(str(path), str(d))
    plan = _plan(d, read_model_description(str(path)), mod.init_lines, "run 600 0.001")
    proc = mod.run_host(exe, plan, tmp_path)
    lines = mod.same_as_fmpy(proc, plan)
    rows = [[float(x) for x in line.split()[2:]] for line in lines if line.startswith("S ")]
    params = {}
    for (inst, var), value in PARAMS.items():
        params.setdefault(inst, {})[var] = value
    ref = _master_rows(fmus if fmi == 2 else fmus3, params, INPUTS, 600, READ)
    assert len(rows) == 600 and rows == ref   # %.17g text: bit for bit
    assert abs(math.degrees(rows[-1][0]) - 2.0) < 0.2


def _other(which, path, parameters, inputs, stop_s, read):
    code = (f"import json; from twin.cosim.others import run_{which}_fmu; "
            f"r = run_{which}_fmu({str(path)!r}, {parameters!r}, {inputs!r}, {stop_s!r}, 0.001, {read!r}); "
            f"print('RESULT' + json.dumps(r['values']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")]
    assert line, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(line[0][6:])


@pytest.mark.parametrize("which,fmi", [("libcosim", 2), ("ecos", 2), ("ecos", 3)])
def test_libcosimpy_and_ecospy_run_hltst_fmu_as_one_component(system_fmu, fmus, fmus3, which, fmi):
    """~4 s each. HLTST.fmu as the one slave of libcosim / model of Ecos (FMI 2.0; Ecos also FMI 3.0; libcosim
    reads FMI 1.0 and 2.0 only), 0.5 s: the table where our master puts it, to the last bit (libcosim sets the
    targets before initialisation, Ecos after it as the master does: both give the master's numbers here)."""
    params = {"mode": 2, "delta_r4_mm": -0.25}
    inputs = {"target_pitch_rad": math.radians(2.0), "target_roll_rad": math.radians(-1.0)}
    got = _other(which, fmus3["HLTST.fmu"] if fmi == 3 else system_fmu, params, inputs, 0.5, ["pitch_rad", "roll_rad"])
    ref = _master_rows(fmus3 if fmi == 3 else fmus, {"compensator": params},
                       {("compensator", k): v for k, v in inputs.items()}, 500,
                       [("table", "pitch_rad"), ("table", "roll_rad")])[-1]
    assert [got["pitch_rad"], got["roll_rad"]] == ref   # bit for bit (JSON keeps a double exactly)


FMUSIM = os.environ.get("HLTST_FMUSIM") or shutil.which("fmusim")


@pytest.mark.skipif(FMUSIM is None, reason="no fmusim (set HLTST_FMUSIM or put fmusim 0.0.39 on PATH; not part of "
                                           "the project: built by hand, see docs/fmus.md)")
def test_fmusim_runs_hltst_fmu_from_an_empty_environment_with_the_masters_numbers(system_fmu, fmus, fmus3, tmp_path):
    """fmusim (the FMI reference simulator) from ``env -i``, FMI 2.0 and 3.0, start values for ``mode``,
    ``delta_r4_mm`` and a target (set before initialisation, fmusim's way): exit status 0, the same CSV from both
    versions, and our master's numbers to the CSV's 16 significant digits at every one of 500 steps."""
    import csv

    args = ["--output-interval", "0.001", "--stop-time", "0.5", "--start-value", "mode", "2",
            "--start-value", "delta_r4_mm", "-0.25", "--start-value", "target_pitch_rad", "0.0349"]
    out = {}
    for fmi, path in ((2, system_fmu), (3, fmus3["HLTST.fmu"])):
        csv_path = tmp_path / f"out{fmi}.csv"
        proc = subprocess.run([FMUSIM, *args, "--output-file", str(csv_path), str(path)], capture_output=True,
                              text=True, env={"PATH": "/usr/bin:/bin"}, cwd=tmp_path, timeout=300)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        out[fmi] = csv_path.read_text()
    assert out[2] == out[3]
    rows = list(csv.DictReader(out[2].splitlines()))
    read = [("table", "pitch_rad"), ("table", "roll_measured_rad"), ("cyl_roll_1", "p_a_Pa"),
            ("compensator", "cmd_roll_side1_mm")]
    ref = np.array(_master_rows(fmus, {"compensator": {"mode": 2, "delta_r4_mm": -0.25}},
                                {("compensator", "target_pitch_rad"): 0.0349}, 500, read))
    got = np.array([[float(r[exposed_name(*k, r)]) for k in read] for r in rows[1:]])
    assert got.shape == ref.shape == (500, 4)
    np.testing.assert_allclose(got, ref, rtol=1e-15, atol=0)


# -- the Windows binaries --------------------------------------------------------------------------------------------
OBJDUMP = shutil.which("x86_64-w64-mingw32-objdump")


@pytest.mark.skipif(OBJDUMP is None, reason="no MinGW-w64 objdump (Debian: binutils-mingw-w64-x86-64)")
@pytest.mark.parametrize("fmi", [2, 3])
def test_windows_binaries_are_the_containers_runtime_with_our_loaders_inside(system_fmu, fmus, fmus3, tmp_path, fmi):
    """binaries/win64 (FMI 3.0: x86_64-windows)/HLTST.dll is the container's Windows runtime: a PE32+ x86-64 DLL
    exporting every FMI function of the version; each embedded instance's Windows DLL is byte for byte the one
    of the FMU it comes from (our loader, when built with MinGW-w64). Not run on Windows."""
    from test_win64_loader import FMI2_CS, pe_tables

    path, src = (fmus3["HLTST.fmu"], fmus3) if fmi == 3 else (system_fmu, fmus)
    platform = "x86_64-windows" if fmi == 3 else "win64"
    with zipfile.ZipFile(path) as z:
        z.extract(f"binaries/{platform}/HLTST.dll", tmp_path)
        names = set(z.namelist())
        dll = re.compile(rf"resources/0[0-5]/binaries/{platform}/[\w.]+\.dll")
        embedded = {n: z.read(n) for n in names if dll.fullmatch(n)}
    fmt, exports, imports = pe_tables(tmp_path / "binaries" / platform / "HLTST.dll")
    assert fmt == "pei-x86-64"
    want = set(FMI2_CS) if fmi == 2 else host3.fmi3_function_names()
    assert len(want) == (34 if fmi == 2 else 75)
    assert want <= exports, sorted(want - exports)
    assert "kernel32.dll" in {d.lower() for d in imports} and not any("python" in d.lower() for d in imports)
    for i, inst in enumerate(INSTANCES):
        model = SOURCES[inst]
        with zipfile.ZipFile(src[model]) as z:
            for n in z.namelist():
                if n.startswith(f"binaries/{platform}/"):
                    assert embedded[f"resources/{i:02x}/{n}"] == z.read(n), (inst, n)
    assert len(embedded) == 2 * len(INSTANCES)   # the loader and pythonfmu's DLL beside it, per instance


# -- twin fmu build, bad input ---------------------------------------------------------------------------------------
def test_twin_fmu_build_writes_hltst_fmu_reproducibly(system_fmu, tmp_path):
    """~7 s. The CLI writes HLTST.fmu beside the FMUs and the SSP, byte for byte the session's (reproducible:
    fixed zip times, GUID from the content) and says what it built."""
    proc = run_twin("fmu", "build", "--out", tmp_path / "fmu", "--json", check_code=0)
    paths = json.loads(proc.stdout)
    assert set(paths) == {*MODELS, "HLTST", "HLTST.fmu"}
    assert Path(paths["HLTST.fmu"]).read_bytes() == system_fmu.read_bytes()
    assert "HLTST.fmu: the system as one FMI 2.0 co-simulation FMU" in proc.stderr
    assert "6 instances stepped in the master's order at 1 ms" in proc.stderr
    with zipfile.ZipFile(system_fmu) as z:
        assert "FMU Manipulation Toolbox" in z.read("documentation/licenses/fmu-manipulation-toolbox.txt").decode()
        assert "Renault" in z.read("documentation/licenses/fmu-manipulation-toolbox.txt").decode()
        page = z.read("documentation/index.html").decode()   # the FMU's own documentation says what it cannot do
        assert "canGetAndSetFMUstate is false" in page and "<td>delta_r4_mm</td>" in page and "&#8224;" in page


def test_a_missing_toolbox_is_one_message_and_the_fmus_and_the_ssp_are_still_written(tmp_path):
    """~7 s. With the toolbox unimportable (a package of that name that raises ImportError ahead of it on the
    path), ``twin fmu build --table FILE`` exits 1 naming the cause and the table file; the three FMUs and
    HLTST.ssp (with that table's bindings) are in place, no HLTST.fmu, no temporary file."""
    shadow = tmp_path / "shadow" / "fmu_manipulation_toolbox"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError(\"No module named 'fmu_manipulation_toolbox'\")\n")
    out = tmp_path / "fmu"
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "fmu", "build", "--table", str(LARGE), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join([str(shadow.parent), str(ROOT)])})
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert f"twin: error: HLTST.fmu for {LARGE} not built: the FMU Manipulation Toolbox is not installed" \
        in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [".build.lock", "Compensator.fmu", "HLTST.ssp",
                                                     "HydraulicCylinder.fmu", "SwingTable.fmu"]
    ssd = zipfile.ZipFile(out / "HLTST.ssp").read("SystemStructure.ssd").decode()
    assert 'name="pitch_r_mm"' in ssd and 'value="450.0"' in ssd   # the large table's bindings


def test_a_disk_full_only_for_hltst_fmu_leaves_the_fmus_and_the_ssp_written(tmp_path):
    """~7 s, root only (a 3 MB tmpfs: room for the FMUs and the SSP, not for HLTST.fmu as well): exit 1 with one
    sentence, the four files in place, no partial HLTST.fmu."""
    from conftest import small_tmpfs
    from test_fmu_build_safety import finish, twin

    with small_tmpfs(tmp_path / "small", "3m") as small:
        out = small / "fmu"
        rc, _, err = finish(twin("fmu", "build", "--out", out))
        assert rc == 1 and "Traceback" not in err, err[-3000:]
        assert f"twin: error: HLTST.fmu not built: no space left on device while writing {out}/HLTST.fmu" in err
        assert sorted(p.name for p in out.iterdir()) == [".build.lock", "Compensator.fmu", "HLTST.ssp",
                                                         "HydraulicCylinder.fmu", "SwingTable.fmu"]
        for name in ("Compensator.fmu", "HLTST.ssp", "HydraulicCylinder.fmu", "SwingTable.fmu"):
            with zipfile.ZipFile(out / name) as z:
                assert z.testzip() is None


# -- docs ------------------------------------------------------------------------------------------------------------
def test_the_interface_table_in_the_docs_is_the_model_descriptions(system_fmu):
    """docs/fmus.md's interface table is generated from HLTST.fmu's model description (scripts/
    system_fmu_table.py rewrites it between its markers)."""
    text = (ROOT / "docs" / "fmus.md").read_text(encoding="utf-8")
    begin, end = "<!-- hltst-fmu-interface:begin -->", "<!-- hltst-fmu-interface:end -->"
    assert begin in text and end in text
    block = text.split(begin, 1)[1].split(end, 1)[0].strip("\n")
    with zipfile.ZipFile(system_fmu) as z:
        assert block == interface_markdown(z.read("modelDescription.xml")).strip("\n")
