"""Portable FMU state (issue 23, part 1): a state serialised by one instance resumes in a fresh instance, in this
process (fmpy) and in a new process (the project's C host from an empty environment), bit for bit as the
uninterrupted run; a state of another FMU, another build, or damaged bytes is refused with an error status and a
message, and the refusing instance goes on unharmed."""
import math
import shutil
import struct
import zlib

import pytest
from fmpy import read_model_description

from conftest import load_slave
from test_native_host import MODELS, host, init_lines, run_host, unzipped, vrs  # noqa: F401 (fixtures)

INPUTS = {
    "SwingTable": {"len_pitch_side1_mm": 190.0, "len_pitch_side2_mm": 190.3, "len_roll_side1_mm": 140.0,
                   "len_roll_side2_mm": 139.8, "payload_kg": 1200.0},
    "Compensator": {"target_pitch_rad": math.radians(2.5), "target_roll_rad": math.radians(-1.5)},
    "HydraulicCylinder": {"length_cmd_mm": 190.0, "load_N": 650.0},
}


needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc): the FMUs keep pythonfmu's "
                                                                   "binary and the native host cannot be built")


def params(name, vr):
    """Parameters away from their defaults, so that a restore that dropped them would show."""
    if name == "Compensator":
        return {vr["mode"]: 2, vr["delta_r4_mm"]: -0.25, vr["delta_r5_mm"]: 0.4}
    if name == "SwingTable":
        return {vr["incl_noise_deg"]: 0.01, vr["seed"]: 7, vr["delta_pitch_side1_mm"]: 0.3}
    return {vr["bore_mm"]: 50.0, vr["supply_pressure_Pa"]: 12e6}


def head(unzipped, name, inst="i"):
    d, md = unzipped[name]
    return [f"load f {d} {md.coSimulation.modelIdentifier}", f"inst {inst} f {md.guid}"]


def io_lines(unzipped, name, with_inputs=True):
    _, md = unzipped[name]
    vr = vrs(md)
    lines = [f"real i {vr[k]} {v!r}" for k, v in INPUTS[name].items()] if with_inputs else []
    return lines + ["step i"] + [f"out i {v.valueReference}" for v in md.modelVariables if v.causality == "output"]


def rows(proc):
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return [line for line in proc.stdout.splitlines() if line.startswith("S ")]


@needs_cc
@pytest.mark.parametrize("name", MODELS)
def test_a_state_file_resumes_in_a_new_process_bit_for_bit(host, unzipped, tmp_path, name):
    _, md = unzipped[name]
    vr = vrs(md)
    init = init_lines("i", params(name, vr))
    full = rows(run_host(host, head(unzipped, name) + init + io_lines(unzipped, name) + ["run 1000 0.001"],
                         tmp_path, name="full.txt"))
    state = tmp_path / "state.bin"
    saved = run_host(host, head(unzipped, name) + init + io_lines(unzipped, name)
                     + ["run 500 0.001", f"savefile i {state}", "free i", "unload f"], tmp_path, name="save.txt")
    assert rows(saved) == full[:500] and f"savefile i {state.stat().st_size} bytes" in saved.stdout
    # a fresh instance in a new process, restored as fmusim does it (no initialisation, no inputs set: the state
    # carries them), and one initialised first with other parameters and inputs (the state's replace them)
    other = {k: (0 if isinstance(v, int) else v * 1.1) for k, v in params(name, vr).items()}
    for pre in ([], init_lines("i", other) + [f"real i {vr[k]} {v * 0.9!r}" for k, v in INPUTS[name].items()]):
        plan = head(unzipped, name) + pre + [f"loadfile i {state}"] + io_lines(unzipped, name, with_inputs=False)
        resumed = run_host(host, plan + ["rewind 500", "run 500 0.001"], tmp_path, name="resume.txt")
        assert rows(resumed) == full[500:]   # %.17g text of every output: bit for bit
    assert full[500] != full[-1]   # the second half moves (the comparison is not of a resting model)


def corrupt(data, what):
    """A damaged copy of a serialised state; 'guid' is a well-formed state of another build (CRC recomputed)."""
    nl = data.index(b"\n")
    words, payload = data[:nl].split(b" "), data[nl + 1:]
    if what == "truncated":
        return data[:-7]
    if what == "flipped":
        i = len(payload) // 2
        return data[:nl + 1] + payload[:i] + bytes([payload[i] ^ 0x01]) + payload[i + 1:]
    if what == "format":
        words[1] = b"99"
        return b" ".join(words) + b"\n" + payload
    if what == "guid":
        guid = b"{00000000-0000-5000-8000-000000000000}"
        payload = payload.replace(words[2], guid)
        words[2], words[3], words[4] = guid, str(len(payload)).encode(), b"%08x" % zlib.crc32(payload)
        return b" ".join(words) + b"\n" + payload
    if what == "garbage":
        return b"\x00\xff not a state at all" * 3
    raise ValueError(what)


@needs_cc
def test_a_state_of_another_fmu_build_or_damaged_bytes_is_refused(host, unzipped, tmp_path):
    cyl = tmp_path / "cyl.bin"
    proc = run_host(host, head(unzipped, "HydraulicCylinder") + init_lines("i") + io_lines(unzipped, "HydraulicCylinder")
                    + ["run 20 0.001", f"savefile i {cyl}"], tmp_path, name="cyl.txt")
    rows(proc)
    table = tmp_path / "table.bin"
    proc = run_host(host, head(unzipped, "SwingTable") + init_lines("i") + io_lines(unzipped, "SwingTable")
                    + ["run 20 0.001", f"savefile i {table}"], tmp_path, name="table.txt")
    rows(proc)
    files = {"another FMU": cyl}
    for what in ("truncated", "flipped", "format", "guid", "garbage"):
        files[what] = tmp_path / f"{what}.bin"
        files[what].write_bytes(corrupt(table.read_bytes(), what))
    d, md = unzipped["Compensator"]
    base = head(unzipped, "SwingTable") + init_lines("i") + io_lines(unzipped, "SwingTable") + ["run 20 0.001"]
    tries = [f"tryload i {path}" for path in files.values()]
    tries += [f"load g {d} {md.coSimulation.modelIdentifier}", f"inst c g {md.guid}", *init_lines("c"), "save c",
              "tryset i c"]
    proc = run_host(host, base + tries + ["run 30 0.001", "free i", "free c"], tmp_path, name="refuse.txt")
    out = proc.stdout
    assert proc.returncode == 0, (proc.returncode, out[-3000:], proc.stderr[-3000:])
    assert out.count("tryload i status 3") == len(files) and "tryset i status 3" in out
    errors = [line for line in out.splitlines() if line.startswith("LOG i 3 error: ")]
    expected = ["state of another FMU or build: its GUID is " + read_model_description(
                    str(unzipped["HydraulicCylinder"][0] / "modelDescription.xml")).guid,
                "the state is truncated or corrupted", "the state is truncated or corrupted",
                "state format 99, this FMU reads format 1",
                "state of another FMU or build: its GUID is {00000000-0000-5000-8000-000000000000}",
                "not a state of an hltst-twin FMU", "fmi2SetFMUstate: not a state of this FMU"]
    assert len(errors) == len(expected)
    for line, text in zip(errors, expected):
        assert text in line, (line, text)
    # the refusing instance is unchanged: its 50 steps equal a run without the refusals
    clean = run_host(host, base + ["run 30 0.001"], tmp_path, name="clean.txt")
    assert rows(proc) == rows(clean)


def bits(values):
    return struct.pack(f"{len(values)}d", *values)


@needs_cc   # the refusal at fmi2DeSerializeFMUstate is the native loader's
@pytest.mark.parametrize("name", MODELS)
def test_fmpy_serialised_state_resumes_in_a_new_instance(fmus, name):
    md = read_model_description(str(fmus[name]))
    outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
    a, vr, _ = load_slave(fmus[name], "a")
    a.setupExperiment(startTime=0.0)
    a.enterInitializationMode()
    for k, v in params(name, vr).items():
        (a.setInteger if isinstance(v, int) else a.setReal)([k], [v])
    a.exitInitializationMode()
    keys = [vr[k] for k in INPUTS[name]]
    a.setReal(keys, list(INPUTS[name].values()))
    for k in range(300):
        a.doStep(k * 1e-3, 1e-3)
    state = a.getFMUstate()
    data = a.serializeFMUstate(state)
    a.freeFMUstate(state)
    ref = []
    for k in range(300, 600):
        a.doStep(k * 1e-3, 1e-3)
        ref.append(bits(a.getReal(outs)))
    b, _, messages = load_slave(fmus[name], "b")   # fresh: not initialised, default parameters and inputs
    state = b.deSerializeFMUstate(data)
    b.setFMUstate(state)
    b.freeFMUstate(state)
    got = []
    for k in range(300, 600):
        b.doStep(k * 1e-3, 1e-3)
        got.append(bits(b.getReal(outs)))
    assert got == ref and not [m for m in messages if m[0] >= 3]
    other = "Compensator" if name != "Compensator" else "SwingTable"
    c, _, messages = load_slave(fmus[other], "c")
    with pytest.raises(Exception, match="fmi2DeSerializeFMUstate"):
        c.deSerializeFMUstate(data)
    assert any(status == 3 and "another FMU or build" in text for status, text in messages)
    for s in (a, b, c):
        s.terminate()
        s.freeInstance()


def base_module():
    """The FMUs' adapter module, imported from its source (it is shipped into each FMU under a unique name)."""
    import importlib.util

    from twin.fmu.common import FMU_SRC

    spec = importlib.util.spec_from_file_location("hltst_fmu_base_for_tests", FMU_SRC / "hltst_fmu_base.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_state_bytes_round_trip_exactly_and_bad_bytes_raise_only_state_error():
    import random

    base = base_module()
    state = {"format": base.STATE_FORMAT, "guid": "{1234}", "model": "M", "initialised": True, "failed": None,
             "variables": {"a": -0.0, "b": float("nan"), "c": 5e-324, "d": 1.7976931348623157e308, "e": 2 ** 70},
             "hidden": {"rng": {"state": 2 ** 127 + 3, "inc": 7}}}
    data = base.encode_state(state)
    back = base.decode_state(data)
    assert bits([back["variables"][k] for k in "abcd"]) == bits([state["variables"][k] for k in "abcd"])
    assert back["variables"]["e"] == 2 ** 70 and back["hidden"] == state["hidden"]
    assert base.encode_state(back) == data   # deterministic bytes
    rnd = random.Random(23)
    damaged = [data[:n] for n in range(0, len(data), 7)] + [b"", b"\n", bytes(range(256))]
    for _ in range(300):
        b = bytearray(data)
        b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        damaged.append(bytes(b))
    for bad in damaged:
        try:
            base.decode_state(bad)
        except base.StateError:
            continue
        assert bad == data   # only the intact bytes decode (a flipped bit is caught by the header or the CRC)
    with pytest.raises(base.StateError, match="exceeds the limit"):
        base.decode_state(b"x" * (base.STATE_MAX_BYTES + 1))
    # the FMI 2.0 glue never raises: a refused state becomes a marker that _set_fmu_state logs
    assert "__invalid__" in base.HltstSlave._fmu_state_from_bytes(b"garbage")


def test_a_well_formed_state_of_other_variables_is_refused_by_python_and_fails_the_next_step(fmus):
    """Past the loader's checks (right header, GUID, CRC), the payload names variables this FMU does not have:
    Python changes nothing, logs the reason, and the next doStep fails (pythonfmu 0.7 cannot fail fmi2SetFMUstate)."""
    s, vr, messages = load_slave(fmus["HydraulicCylinder"], "p")
    init(s)
    s.doStep(0.0, 1e-3)
    taken = s.getFMUstate()
    data = s.serializeFMUstate(taken)
    s.freeFMUstate(taken)
    nl = data.index(b"\n")
    words, payload = data[:nl].split(b" "), data[nl + 1:]
    payload = payload.replace(b'"length_cmd_mm"', b'"length_cmd_in"')
    words[3], words[4] = str(len(payload)).encode(), b"%08x" % zlib.crc32(payload)
    state = s.deSerializeFMUstate(b" ".join(words) + b"\n" + payload)
    before = s.getReal([vr["length_mm"]])
    s.setFMUstate(state)
    s.freeFMUstate(state)
    assert any(status == 3 and "the state's variables are not this FMU's variables" in text
               for status, text in messages)
    assert s.getReal([vr["length_mm"]]) == before   # nothing was changed
    with pytest.raises(Exception):
        s.doStep(1e-3, 1e-3)
    s.terminate()
    s.freeInstance()


def init(s):
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()


@needs_cc   # the state wrapper is the native loader's
def test_get_fmu_state_into_an_existing_state_overwrites_it_and_foreign_pointers_are_refused(fmus):
    """FMI 2.0: fmi2GetFMUstate with a non-NULL *FMUstate overwrites that state (same pointer). Pointers the FMU did
    not hand out are refused by set, serialise and free with fmi2Error, never dereferenced."""
    from ctypes import byref, c_size_t, c_void_p

    s, vr, messages = load_slave(fmus["HydraulicCylinder"], "o")
    init(s)
    s.setReal([vr["length_cmd_mm"]], [195.0])
    state = c_void_p()
    assert s.fmi2GetFMUstate(s.component, byref(state)) == 0
    first = state.value
    for k in range(50):
        s.doStep(k * 1e-3, 1e-3)
    at_50 = s.getReal([vr["length_mm"], vr["velocity_mm_s"]])
    assert s.fmi2GetFMUstate(s.component, byref(state)) == 0 and state.value == first   # overwritten in place
    for k in range(50, 80):
        s.doStep(k * 1e-3, 1e-3)
    s.setFMUstate(state)
    assert s.getReal([vr["length_mm"], vr["velocity_mm_s"]]) == at_50
    s.freeFMUstate(state)
    foreign = c_void_p(id(messages))   # a valid address that is no state of this FMU
    size = c_size_t()
    assert status_of(s.fmi2SetFMUstate, s.component, foreign) == 3
    assert status_of(s.fmi2SerializedFMUstateSize, s.component, foreign, byref(size)) == 3
    assert status_of(s.fmi2FreeFMUstate, s.component, byref(foreign)) == 3
    assert sum("not a state of this FMU" in text for status, text in messages if status == 3) == 3
    s.doStep(80e-3, 1e-3)   # the instance is unharmed
    s.terminate()
    s.freeInstance()


def status_of(fn, *args):
    """The FMI status of an fmpy-wrapped call (fmpy raises for an error status)."""
    from fmpy.fmi1 import FMICallException

    try:
        return fn(*args)
    except FMICallException as exc:
        return exc.status
