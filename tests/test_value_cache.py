"""Values one at a time (the native loader's read cache and buffered Sets, fmu_loader.c): behaviour, not speed.

Every check runs the same calls twice, with the cache (the default) and without it (HLTST_FMU_VALUE_CACHE=0: every
call passed on to pythonfmu as it comes, as the loader did before), and the two must agree exactly: the values
printed by our C hosts (tests/native_host/fmi2_host.c, fmi3_host.c, one value per call) and the statuses and
values (bit for bit) of random call sequences in fmpy. On top: a Get after a Set reads the set value, after a
DoStep the new outputs, after SetFMUstate / Reset the restored ones; two instances keep their own values; an
unknown value reference is refused at its call; a Set the loader kept and Python then refuses fails the next
call, which does not run, with a message; and HLTST.fmu's container, which passes each link value in its own
call, crosses into Python once per instance for its reads and once for its Sets (HLTST_FMU_CALL_STATS).
"""
import math
import re
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from hypothesis import given, settings, strategies as st

ROOT = Path(__file__).resolve().parents[1]
NATIVE = ROOT / "twin" / "fmu" / "native"
EMPTY_ENV = {"PATH": "/usr/bin:/bin"}
CACHE_OFF = {"HLTST_FMU_VALUE_CACHE": "0"}
PLATFORM = {2: "linux64", 3: "x86_64-linux"}

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc): the FMUs keep pythonfmu's "
                                                                     "binary, there is no native loader to test")


@pytest.fixture(scope="module")
def hosts(tmp_path_factory):
    out = {}
    d = tmp_path_factory.mktemp("hosts")
    for v in (2, 3):
        exe = d / f"fmi{v}_host"
        subprocess.run(["cc", "-O1", "-I", str(NATIVE / f"fmi{v}"), "-o", str(exe),
                        str(ROOT / "tests" / "native_host" / f"fmi{v}_host.c"), "-ldl"],
                       check=True, capture_output=True, text=True)
        out[v] = exe
    return out


@pytest.fixture(scope="module")
def cylinders(fmus, fmus3, tmp_path_factory):
    """The HydraulicCylinder FMU of each FMI version, extracted: version → (folder, model description)."""
    out = {}
    for v, built in ((2, fmus), (3, fmus3)):
        d = tmp_path_factory.mktemp(f"cyl{v}")
        extract(str(built["HydraulicCylinder"]), str(d))
        if not (d / "binaries" / PLATFORM[v] / "HydraulicCylinder.pythonfmu.so").exists():
            pytest.skip("the FMUs were built without the native loader (no Python headers at build time)")
        out[v] = (d, read_model_description(str(built["HydraulicCylinder"])))
    return out


def vrs(md):
    return {v.name: v.valueReference for v in md.modelVariables}


def init(v, inst):
    return ([f"setup {inst}"] if v == 2 else []) + [f"enter {inst}", f"exit {inst}"]


def run_host(hosts, v, plan, tmp_path, env=None):
    path = tmp_path / "plan.txt"
    path.write_text("\n".join(plan) + "\n")
    return subprocess.run([str(hosts[v]), str(path)], capture_output=True, text=True, env={**EMPTY_ENV, **(env or {})},
                          timeout=300)


def gets(stdout):
    """The values printed by the plan's `get` commands, in order: [(instance, vr, value)]."""
    return [(w[1], int(w[2]), float(w[3])) for w in (line.split() for line in stdout.splitlines())
            if w[:1] == ["get"]]


def stats(stderr):
    """instance → the counts of its HLTST_FMU_CALL_STATS line."""
    out = {}
    for line in stderr.splitlines():
        if line.startswith("HLTST_FMU_CALL_STATS "):
            kv = dict(w.split("=", 1) for w in line.split()[1:])
            name = kv.pop("instance")
            out[name] = {k: int(x) for k, x in kv.items()}
    return out


@pytest.mark.parametrize("v", (2, 3))
def test_values_read_back_one_at_a_time_as_without_the_cache(hosts, cylinders, tmp_path, v):
    d, md = cylinders[v]
    vr = vrs(md)
    cmd, length, p_a = vr["length_cmd_mm"], vr["length_mm"], vr["p_a_Pa"]
    x0 = float(next(x.start for x in md.modelVariables if x.name == "length_cmd_mm"))
    plan = [f"load cyl {d} HydraulicCylinder", f"inst a cyl {md.guid}", f"inst b cyl {md.guid}",
            *init(v, "a"), *init(v, "b"),
            f"get a {length}",
            f"real a {cmd} {x0 + 5.0!r}", f"real b {cmd} {x0 - 5.0!r}",    # passed on: the first Sets of cmd
            f"real a {cmd} {x0 + 6.5!r}", f"real b {cmd} {x0 - 6.5!r}",    # kept by the loader until the next call
            f"get a {cmd}", f"get b {cmd}",                                  # 1, 2: a Get after a Set
            f"get a {length}", f"get a {p_a}", f"get a {cmd}", f"get a {length}",   # 3-6
            "step a", "run 1 0.001",
            f"get a {length}", f"get a {p_a}", f"get a {length}",           # 7-9: after the DoStep
            "save a", "run 5 0.001",
            f"get a {length}",                                               # 10: five steps later
            "restore a",
            f"get a {length}", f"get a {p_a}",                               # 11, 12: the restored state
            "reset a",
            f"get a {length}", f"get a {cmd}",                               # 13, 14: after Reset
            *init(v, "a"), f"get a {cmd}",                                   # 15
            f"real b {cmd} {x0!r}", f"get b {cmd}",
            "free a", "free b"]
    on = run_host(hosts, v, plan, tmp_path, {"HLTST_FMU_CALL_STATS": "1"})
    off = run_host(hosts, v, plan, tmp_path, {**CACHE_OFF, "HLTST_FMU_CALL_STATS": "1"})
    assert on.returncode == 0 and off.returncode == 0, (on.stdout[-2000:], off.stdout[-2000:])
    assert on.stdout == off.stdout                  # every value printed, bit for bit (%.17g), the same
    g = [value for _inst, _vr, value in gets(on.stdout)]
    assert [inst for inst, _vr, _value in gets(on.stdout)][:3] == ["a", "a", "b"]
    assert g[1] == x0 + 6.5 and g[2] == x0 - 6.5 and g[5] == x0 + 6.5   # the set values; the instances apart
    assert g[0] == g[3] == g[6] and g[7] == g[9] != g[3]                # the DoStep's new output, read twice
    assert g[10] != g[7]
    assert (g[11], g[12]) == (g[7], g[8])                               # the state restored
    assert (g[13], g[14]) == (g[0], x0) and g[15] == x0                 # Reset: the start values
    assert g[16] == x0
    cached, passed = stats(on.stderr), stats(off.stderr)
    assert cached["a"]["get"] == passed["a"]["get"] == 15
    assert cached["a"]["get_python"] < 15 == passed["a"]["get_python"]  # some reads served from the cache
    assert passed["a"]["flush"] == 0 and cached["a"]["flush"] >= 1     # and the kept Set passed on later


@pytest.mark.parametrize("v", (2, 3))
@pytest.mark.parametrize("call", ("tryget a {dim}", "tryget a 9999", "tryreal a {dim} 1.0", "tryreal a 9999 1.0"))
def test_an_unknown_value_reference_is_refused_at_its_call(hosts, cylinders, tmp_path, v, call):
    """After reads served from the cache and Sets kept by the loader: the same status as without the cache, at the
    call itself (a reference Python never accepted is passed on as it comes)."""
    d, md = cylinders[v]
    vr = vrs(md)
    cmd, length, p_a = vr["length_cmd_mm"], vr["length_mm"], vr["p_a_Pa"]
    dim = max(vr.values()) + 1   # just past the last value reference
    plan = [f"load cyl {d} HydraulicCylinder", f"inst a cyl {md.guid}", *init(v, "a"),
            f"get a {length}", f"get a {p_a}", "step a", "run 1 0.001", f"get a {length}", f"get a {p_a}",
            f"real a {cmd} 181.0", f"real a {cmd} 182.0", f"get a {cmd}", f"real a {cmd} 183.0",
            call.format(dim=dim)]   # pythonfmu answers an unknown reference with fmi2Fatal: nothing after it
    on, off = run_host(hosts, v, plan, tmp_path), run_host(hosts, v, plan, tmp_path, CACHE_OFF)
    assert on.returncode == off.returncode == 0, on.stdout[-2000:]
    last = [line for line in on.stdout.splitlines() if line.startswith("try")]
    assert len(last) == 1 and last == [line for line in off.stdout.splitlines() if line.startswith("try")]
    last = last[0]
    assert re.fullmatch(r"try(get|real) a \d+ status [34]", last), last   # fmi2Error / fmi2Fatal at the call


@pytest.mark.parametrize("v", (2, 3))
def test_a_kept_set_that_python_refuses_fails_the_next_call_which_does_not_run(hosts, cylinders, tmp_path, v):
    """Our slaves accept any double for a Real variable, so the loader keeps a Set of a reference Python accepted
    before; here the slave is patched to refuse one value: without the cache the Set itself fails; with it the Set
    returns OK, and the next call (the DoStep) passes it on, returns Python's status without stepping, and the
    host's logger says which Set it was."""
    d0, md = cylinders[v]
    d = tmp_path / "patched"
    shutil.copytree(d0, d)
    module = (d / "resources" / "slavemodule.txt").read_text().strip()
    method = "set_real" if v == 2 else "set_float64"
    with open(d / "resources" / f"{module}.py", "a") as f:
        f.write(f"\n\n_accept = HydraulicCylinder.{method}\n\n\n"
                f"def _refuse_12345(self, vrs, values):\n"
                f"    if any(x == 12345.0 for x in values):\n"
                f"        raise ValueError('12345.0 refused by the patched slave')\n"
                f"    return _accept(self, vrs, values)\n\n\n"
                f"HydraulicCylinder.{method} = _refuse_12345\n")
    cmd = vrs(md)["length_cmd_mm"]
    plan = [f"load cyl {d} HydraulicCylinder", f"inst a cyl {md.guid}", *init(v, "a"),
            f"real a {cmd} 181.0", f"tryreal a {cmd} 12345.0", "step a", "run 1 0.001"]
    off = run_host(hosts, v, plan[:-2], tmp_path, CACHE_OFF)
    assert re.search(rf"^tryreal a {cmd} status [34]$", off.stdout, re.M), off.stdout[-2000:]
    on = run_host(hosts, v, plan, tmp_path)
    assert f"tryreal a {cmd} status 0" in on.stdout
    assert on.returncode == 3 and re.search(rf"ERROR fmi{v}DoStep\(a\) returned status [34]", on.stdout)
    assert "S 1" not in on.stdout
    setter = "fmi2SetReal" if v == 2 else "fmi3SetFloat64"
    assert re.search(rf"LOG .*a: {setter} of 1 value\(s\) since the last other call \(kept by the loader, passed on "
                     r"now\) returned status [34]: this call did not run", on.stdout), on.stdout[-3000:]


def test_hltst_fmu_crosses_into_python_once_per_instance_for_its_reads_and_its_sets(system_fmu, monkeypatch, capfd):
    """The container reads each output and sets each input in its own call (24 Sets, 28 Gets and 6 DoSteps a
    step); through the loader that is one Set, one DoStep and one Get per instance (18 calls into Python a step,
    as our master makes), and the same numbers bit for bit."""
    import numpy as np

    from twin.fmu.common import ROOT as root
    from twin.runner.inputs.scenario import load_scenario
    from twin.runner.experiments.system_run import run_system_fmu, trajectory_schedule

    schedule = trajectory_schedule(load_scenario(root / "scenarios" / "trajectory_demo.toml"))
    steps = schedule.n_steps = 1000
    monkeypatch.setenv("HLTST_FMU_CALL_STATS", "1")
    capfd.readouterr()
    runs = {}
    for mode in ("1", "0"):
        monkeypatch.setenv("HLTST_FMU_VALUE_CACHE", mode)
        values = run_system_fmu(system_fmu, schedule)["values"]
        runs[mode] = (values, {k: s for k, s in stats(capfd.readouterr().err).items() if k.startswith("HLTST.")})
    (cached, on), (passed, off) = runs["1"], runs["0"]
    assert all(np.array_equal(cached[k].view(np.uint64), passed[k].view(np.uint64)) for k in cached)
    assert len(on) == len(off) == 6

    def python_calls(s):
        return s["get_python"] + s["set_python"] + s["flush"] + s["other"]

    for inst, s in on.items():
        assert s["get"] == off[inst]["get"] >= 4 * steps and off[inst]["get_python"] == s["get"]
        assert s["get_python"] <= steps + 15                      # one read a step (+ initialisation)
        assert s["set_python"] + s["flush"] <= steps + 60         # one Set a step (+ initialisation's)
    assert sum(python_calls(s) for s in on.values()) / steps < 18.5
    assert sum(python_calls(s) for s in off.values()) / steps > 57.9


# ---- random call sequences, with and without the cache, in fmpy ----------------------------------------------------

def _bits(values):
    return tuple(struct.pack("<d", float(x)) for x in values)


class Pair:
    """Two instances of one FMU, with (the default) and without the cache, driven by the same calls."""

    def __init__(self, v, d, md, monkeypatch):
        self.v, self.md, self.t = v, md, 0.0
        self.vr = vrs(md)
        real = "Real" if v == 2 else "Float64"
        self.reals = sorted(x.valueReference for x in md.modelVariables if x.type == real)
        self.slaves = []
        for i, mode in enumerate(("1", "0")):
            monkeypatch.setenv("HLTST_FMU_VALUE_CACHE", mode)   # read at instantiation
            cls = FMU2Slave if v == 2 else FMU3Slave
            s = cls(guid=md.guid, unzipDirectory=str(d), modelIdentifier="HydraulicCylinder", instanceName=f"p{i}")
            s.instantiate(loggingOn=False)
            self.slaves.append(s)
        self.states = [None, None]

    def both(self, fn):
        out = []
        for i, s in enumerate(self.slaves):
            try:
                out.append((0, fn(i, s)))
            except FMICallException as exc:
                out.append((int(exc.status), None))
        assert out[0] == out[1]
        return out[0]

    def start(self):
        def go(i, s):
            s.reset()
            if self.v == 2:
                s.setupExperiment(startTime=0.0)
                s.enterInitializationMode()
            else:
                s.enterInitializationMode(startTime=0.0)
            s.exitInitializationMode()
            self.states[i] = None
        self.both(go)
        self.t = 0.0

    def apply(self, op):
        kind = op[0]
        if kind == "get":
            refs = [self.reals[k % len(self.reals)] for k in op[1]]
            return self.both(lambda i, s: _bits(s.getReal(refs) if self.v == 2 else s.getFloat64(refs)))
        if kind == "set":
            refs = [self.vr[name] for name, _ in op[1]]
            vals = [x for _, x in op[1]]
            return self.both(lambda i, s: s.setReal(refs, vals) if self.v == 2 else s.setFloat64(refs, vals))
        if kind == "step":
            t = self.t
            self.t += 1e-3

            def step(i, s):
                s.doStep(t, 1e-3)
            return self.both(step)
        if kind == "save":
            def save(i, s):
                self.states[i] = s.getFMUstate() if self.v == 2 else s.getFMUState()
            return self.both(save)
        if kind == "restore":
            if self.states[0] is None:
                return None
            return self.both(lambda i, s: s.setFMUstate(self.states[i]) if self.v == 2
                             else s.setFMUState(self.states[i]))
        if kind == "reset":
            return self.start()
        raise AssertionError(kind)


INPUT_VALUES = st.one_of(
    st.tuples(st.just("length_cmd_mm"), st.floats(160.0, 220.0)),
    st.tuples(st.just("load_N"), st.floats(-3000.0, 3000.0)),
    st.tuples(st.just("fault_fail"), st.sampled_from([0.0, 0.0, 0.0, 1.0])))   # 1.0: the next DoStep discards
OPS = st.one_of(
    st.tuples(st.just("get"), st.lists(st.integers(0, 1000), min_size=1, max_size=6)),
    st.tuples(st.just("set"), st.lists(INPUT_VALUES, min_size=1, max_size=3)),
    st.tuples(st.just("step")), st.tuples(st.just("step")),
    st.tuples(st.just("save")), st.tuples(st.just("restore")), st.tuples(st.just("reset")))


@pytest.mark.parametrize("v", (2, 3))
def test_random_call_sequences_give_the_same_statuses_and_values_with_and_without_the_cache(cylinders, monkeypatch,
                                                                                            v):
    d, md = cylinders[v]
    pair = Pair(v, d, md, monkeypatch)

    @settings(max_examples=40, deadline=None)
    @given(st.lists(OPS, min_size=1, max_size=40))
    def check(ops):
        pair.start()
        for op in ops:
            pair.apply(op)

    try:
        check()
    finally:
        for s in pair.slaves:
            s.freeInstance()


@pytest.mark.parametrize("v", (2, 3))
def test_a_host_that_only_sets_is_passed_on_every_so_often_and_reads_the_last_value(cylinders, monkeypatch, v):
    d, md = cylinders[v]
    pair = Pair(v, d, md, monkeypatch)
    try:
        pair.start()
        cmd = pair.vr["length_cmd_mm"]
        for k in range(10000):   # past the loader's buffer (4096 values): passed on when it fills
            pair.apply(("set", [("length_cmd_mm", 170.0 + k * 1e-3)]))
        assert pair.apply(("get", [pair.reals.index(cmd)]))[1] == _bits([170.0 + 9999 * 1e-3])
    finally:
        for s in pair.slaves:
            s.freeInstance()


@pytest.mark.parametrize("v", (2, 3))
@pytest.mark.parametrize("name", ("SwingTable", "Compensator", "HydraulicCylinder"))
def test_every_real_variable_takes_any_double_in_step_mode(fmus, fmus3, tmp_path, monkeypatch, v, name):
    """What the buffered Sets rest on: a Set of a Real (Float64) variable that Python accepted once is accepted
    again, whatever the value (hltst_fmu_base.set_real, hltst_fmu3_base.set_float64); passed on one by one."""
    built = fmus if v == 2 else fmus3
    extract(str(built[name]), str(tmp_path))
    md = read_model_description(str(built[name]))
    real = "Real" if v == 2 else "Float64"
    refs = [x.valueReference for x in md.modelVariables if x.type == real]
    monkeypatch.setenv("HLTST_FMU_VALUE_CACHE", "0")
    cls = FMU2Slave if v == 2 else FMU3Slave
    s = cls(guid=md.guid, unzipDirectory=str(tmp_path), modelIdentifier=name, instanceName="any")
    s.instantiate(loggingOn=False)
    try:
        if v == 2:
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
        else:
            s.enterInitializationMode(startTime=0.0)
        s.exitInitializationMode()
        for value in (math.nan, math.inf, -math.inf, -0.0, 1e308, -5e-324):
            for r in refs:
                (s.setReal if v == 2 else s.setFloat64)([r], [value])   # fmpy raises above fmi2Warning
                got = (s.getReal if v == 2 else s.getFloat64)([r])[0]
                assert _bits([got]) == _bits([value])
    finally:
        s.freeInstance()
