"""Hostile numbers and shapes on every input surface (issue 13 §1–3): scenario TOML, --set, identify CSV, CLI numbers.

Every generated case gives either success with every value inside its documented bound (``LIMITS``), or exit 2 /
an error naming the file, key and line (``--set: key``, or the CSV row and column): never a traceback, never a
silently wrong result. All cases here but the last fail before any FMU is loaded; the last runs the
real FMUs at a corner of the limits.
"""
import contextlib
import csv
import io
import json
import math
import re

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from twin.cli import build_parser, main
from twin.runner.experiments.campaign import preflight
from twin.runner.inputs.data import load_identification_csv
from twin.runner.inputs.scenario import (EXPERIMENT_KEYS, LIMITS, SCHEMA, ScenarioError, limits_markdown,
                                  parse_scenario)

from conftest import DATA, ROOT, run_twin

PAPER_CSV = (DATA / "identification_experiments.csv").read_text()
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                       HealthCheck.function_scoped_fixture])


# -- hostile TOML values ----------------------------------------------------------------------------------------
def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"


_numbers = st.one_of(
    st.integers(-2**70, 2**70), st.sampled_from([0, -1, 1, 2**31 - 1, 2**31, 2**32, 2**63 - 1, 2**63, 10**25]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-12, 1e-5, 0.5, 5.0, 60.0, 3600.0, 1e6, 1e12, 1e308, float("nan"), float("inf")]))
_scalars = st.one_of(_numbers, st.booleans(), st.text(alphabet="abcxyz_-. linearpitchroll", max_size=12),
                     st.sampled_from(["linear", "compensated", "pitch", "roll", "table", "incl_stuck"]))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.sampled_from("abc"), inner, max_size=2)),
                       max_leaves=8)

KINDS = tuple(EXPERIMENT_KEYS)
SECTION_KEYS = [(s, k) for s, fields in SCHEMA.items() if s for k in fields]


def _assert_within_limits(scen) -> None:
    """A scenario that loaded holds only values inside their documented bounds."""
    for section in ("run", "plant", "controller", "load", "experiment"):
        for key, value in getattr(scen, section).items():
            limit = LIMITS.get(f"{section}.{key}")
            if limit is None:
                continue
            for v in value if isinstance(value, list) else [value]:
                assert not isinstance(v, bool) and limit.problem(v) is None, (section, key, v)
    for f in scen.faults:
        assert LIMITS["faults.time_s"].problem(f["time_s"]) is None
    if scen.kind == "trajectory":
        t = [p[0] for p in scen.experiment["points"]]
        assert all(math.isfinite(x) and 0 <= x <= 3600 for x in t) and all(b > a for a, b in zip(t, t[1:]))


def _load_or_refuse(text, key_hint=None, overrides=None):
    try:
        scen = parse_scenario(text, "fz.toml", overrides)
    except ScenarioError as exc:
        msg = str(exc)
        if overrides:
            assert msg.startswith("--set: ") or msg.startswith("fz.toml"), msg
        else:
            assert msg.startswith("fz.toml"), msg
        if key_hint and "not valid TOML" not in msg:
            assert key_hint in msg, (key_hint, msg)
        return None
    _assert_within_limits(scen)
    try:
        preflight(scen)   # the CLI maps its ValueError to exit 2 as well
    except ValueError as exc:
        assert str(exc)
    return scen


@FAST
@given(st.sampled_from(KINDS), st.sampled_from(SECTION_KEYS), _values)
def test_scenario_hostile_value_for_every_key(kind, section_key, value):
    section, key = section_key
    text = f'name = "t"\nkind = "{kind}"\n\n[{section}]\n{key} = {_toml(value)}\n'
    try:
        scen = parse_scenario(text, "fz.toml")
    except ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("fz.toml"), msg
        if exc.key == f"{section}.{key}":
            assert exc.line == 5, msg
        else:  # a bound involving several values names the other key and this one's value, or TOML syntax
            assert "not valid TOML" in msg or exc.key in LIMITS or exc.key.startswith("experiment."), msg
        return
    _assert_within_limits(scen)


@FAST
@given(st.sampled_from(KINDS), st.sampled_from(["time_s", "value", "kind", "instance"]), _values,
       st.sampled_from(["incl_stuck", "incl_dropout", "leakage", "supply_loss", "sensor_drift", "end_stop"]))
def test_fault_entries_hostile_values(kind, key, value, fault_kind):
    entry = {"time_s": 1.0, "instance": "table" if fault_kind.startswith("incl") else "cyl_pitch_1",
             "kind": fault_kind, key: value}
    body = "\n".join(f"{k} = {_toml(v)}" for k, v in entry.items())
    points = "[experiment]\npoints = [[0, 1, 0], [1, 0, 0]]\n" if kind == "trajectory" else ""
    text = f'name = "t"\nkind = "{kind}"\n{points}[[faults]]\n{body}\n'
    scen = _load_or_refuse(text, "faults[0]")
    if scen is not None and "value" in scen.faults[0]:
        assert LIMITS[f"faults.value {fault_kind}"].problem(scen.faults[0]["value"]) is None


@FAST
@given(st.sampled_from(KINDS), st.sampled_from(SECTION_KEYS + [("plant", "nope"), ("x", "y")]),
       st.one_of(_values.map(_toml), st.text(max_size=30)))
def test_set_overrides_hostile(kind, section_key, raw):
    section, key = section_key
    base = f'name = "t"\nkind = "{kind}"\n'
    if kind == "trajectory":
        base += "[experiment]\npoints = [[0, 1, 0], [1, 0, 0]]\n"
    _load_or_refuse(base, f"{section}.{key}" if section in SCHEMA else None, [f"{section}.{key}={raw}"])


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_scenario_text_mutations_of_every_shipped_file(data):
    name = data.draw(st.sampled_from(["campaign", "identification", "trajectory_demo", "uniform_rated_load"]))
    text = (ROOT / "scenarios" / f"{name}.toml").read_text()
    numbers = list(re.finditer(r"(?<![A-Za-z_])-?\d+(\.\d+)?(e-?\d+)?", text))
    for _ in range(data.draw(st.integers(1, 3))):
        m = data.draw(st.sampled_from(numbers))
        text = text[:m.start()] + _toml(data.draw(_values)) + text[m.end():]
        numbers = list(re.finditer(r"(?<![A-Za-z_])-?\d+(\.\d+)?(e-?\d+)?", text))
        if not numbers:
            break
    _load_or_refuse(text)


# -- the examples of issue 13 (each refused at load time, naming key and line) ---------------------------------
CAMPAIGN = 'name = "t"\nkind = "campaign"\n'
TRAJ = 'name = "t"\nkind = "trajectory"\n'


@pytest.mark.parametrize("text, key, line, needle", [
    (CAMPAIGN + '[experiment]\ncontrollers = [["linear"]]\n', "experiment.controllers", 4, "entry 1 must be a string"),
    (CAMPAIGN + '[experiment]\ncontrollers = [{a = 1}]\n', "experiment.controllers", 4, "entry 1 must be a string"),
    (CAMPAIGN + '[experiment]\ncontrollers = {a = 1}\n', "experiment.controllers", 4, "must be a list"),
    (CAMPAIGN + '[experiment]\ncontrollers = ["linear", "linear"]\n', "experiment.controllers", 4, "twice"),
    (CAMPAIGN + '[experiment]\nruns = "5"\n', "experiment.runs", 4, "must be an integer"),
    (CAMPAIGN + '[run]\nstep_s = true\n', "run.step_s", 4, "must be a number"),
    (CAMPAIGN + '[run]\nmax_move_s = 1e12\n', "run.max_move_s", 4, "within (0, 60] s"),
    (CAMPAIGN + '[run]\nstep_s = 1e-5\nmax_move_s = 50\n', "run.max_move_s", 5, "steps"),
    (CAMPAIGN + '[run]\nsettle_dwell_s = 5\n', "run.settle_dwell_s", 4, "shorter than run.max_move_s"),
    (CAMPAIGN + '[run]\nseed = -1\n', "run.seed", 4, "within [0, 2147483647]"),
    (CAMPAIGN + '[run]\nmax_move_s = 2e-5\nsettle_dwell_s = 1e-5\n', "run.settle_dwell_s", 5, "shorter than one step"),
    (CAMPAIGN + 'run.seed = -1\n', "run.seed", 3, "within [0, 2147483647]"),
    (CAMPAIGN + '[plant]\nseed = 4294967296\n', "plant.seed", 4, "within [0, 2147483647]"),
    (CAMPAIGN + '[plant]\nseed = 2147483648\n', "plant.seed", 4, "within [0, 2147483647]"),
    (CAMPAIGN + '[plant]\nseed = 99999999999999999999\n', "plant.seed", 4, "integer of 20 digits"),
    (CAMPAIGN + '[plant]\npulleys_per_side = 9223372036854775807\n', "plant.pulleys_per_side", 4, "within [1, 16]"),
    (CAMPAIGN + '[plant]\ndelta_pitch_side2_mm = 1e6\n', "plant.delta_pitch_side2_mm", 4, "within [-5, 5] mm"),
    (CAMPAIGN + '[plant]\ncontact_stiffness_N_per_mm = 1000\n', "plant.contact_stiffness_N_per_mm", 4, "deflects"),
    (CAMPAIGN + '[experiment]\npayloads_kg = [nan]\n', "experiment.payloads_kg", 4, "must be finite"),
    (CAMPAIGN + '[experiment]\npayloads_kg = [0, 1e5]\n', "experiment.payloads_kg", 4, "entry 2 must be within"),
    (CAMPAIGN + '[experiment]\npayloads_kg = [true]\n', "experiment.payloads_kg", 4, "must be a number"),
    (CAMPAIGN + '[[faults]]\ntime_s = 1\ninstance = "cyl_pitch_1"\nkind = "leakage"\nvalue = -1e-11\n',
     "faults[0].value", 7, "within [0, 1e-09]"),
    (CAMPAIGN + '[[faults]]\ntime_s = 1e12\ninstance = "table"\nkind = "incl_stuck"\n', "faults[0].time_s", 4,
     "within [0, 3600] s"),
    (CAMPAIGN + '[[faults]]\ntime_s = 1\ninstance = "table"\nkind = "incl_stuck"\nvalue = 2\n', "faults[0].value", 7,
     "takes no value"),
    (TRAJ + '[experiment]\npoints = [[inf, 1, 0]]\n', "experiment.points", 4, "time must be finite"),
    (TRAJ + '[experiment]\npoints = [[nan, 1, 0]]\n', "experiment.points", 4, "time must be finite"),
    (TRAJ + '[experiment]\npoints = [[-0.5, 1, 0]]\n', "experiment.points", 4, "time must be within [0, 3600] s"),
    (TRAJ + '[experiment]\npoints = [[1e12, 1, 0]]\n', "experiment.points", 4, "time must be within [0, 3600] s"),
    (TRAJ + '[experiment]\npoints = [[0, 1, 0], [2, 1, 0], [1, 0, 0]]\n', "experiment.points", 4, "must increase"),
    (TRAJ + '[experiment]\npoints = [[0, 1, 0], [0.0001, 1, 0]]\n', "experiment.points", 4, "less than one step"),
    (TRAJ + '[experiment]\npoints = [[0, 1, nan]]\n', "experiment.points", 4, "angle must be finite"),
    (TRAJ + '[experiment]\npoints = [[0, 1]]\n', "experiment.points", 4, "three numbers"),
    (TRAJ + '[run]\nhold_s = 1e12\n[experiment]\npoints = [[0, 1, 0]]\n', "run.hold_s", 4, "within [0, 3600] s"),
    (TRAJ + '[run]\nhold_s = 3000\n[experiment]\npoints = [[0, 1, 0], [1000, 1, 0]]\n', "run.hold_s", 4,
     "ends at 4000 s"),
    (TRAJ + '[run]\nstep_s = 1e-5\n[experiment]\npoints = [[0, 1, 0], [1000, 1, 0]]\n', "run.step_s", 4, "steps"),
    (CAMPAIGN + 'description = "' + "x" * 5000 + '"\n', "description", 3, "at most 4096 characters"),
    (CAMPAIGN + '[experiment]\nlayers = ["pitch"]\n', "experiment.layers", 4, "both layers"),
    (CAMPAIGN + '[experiment]\nlayers = ["pitch", "pitch"]\n', "experiment.layers", 4, "given twice"),
    ('name = "t"\nkind = "identification"\n[experiment]\nstep_deg = 3\nmax_deg = 2\n', "experiment.step_deg", 4,
     "larger than experiment.max_deg"),
    (CAMPAIGN + 'run = 5\n', "run", 3, "must be a [run] table"),
    (CAMPAIGN + '[experiment]\ncontrollers = ["linear", "load_aware"]\npayloads_kg = [0]\n', "experiment.controllers",
     4, "needs a payload > 0"),
    (TRAJ + '[experiment]\npoints = [[0, 1, 0]]\n[[faults]]\ntime_s = 0.5\ninstance = "table"\nkind = "incl_stuck"\n',
     "faults[0].time_s", 6, "would never start"),
])
def test_issue_examples_refused_at_load(text, key, line, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(text, "e.toml")
    e = exc.value
    assert (e.key, e.line) == (key, line) and needle in str(e), str(e)
    assert str(e).startswith(f"e.toml:{line}: {key}: ")


@pytest.mark.parametrize("text, needle", [
    (CAMPAIGN + "x = " + "[" * 5000 + "]" * 5000 + "\n", "h.toml:3: not valid TOML: nested too deeply"),
    (CAMPAIGN + "[plant]\nseed = " + "9" * 5000 + "\n", "h.toml:4: not valid TOML: an integer of more than 4000"),
    ("#" * (1 << 20) + "\n", "h.toml: 1048577 characters; a scenario is at most 1048576 bytes"),
])
def test_deep_huge_and_long_files(text, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(text, "h.toml")
    assert str(exc.value).startswith(needle), str(exc.value)


@pytest.mark.parametrize("override, needle", [
    ("plant.seed=99999999999999999999", "--set: plant.seed: must be within [0, 2147483647], got an integer"),
    ("plant.seed=" + "9" * 5000, "--set: plant.seed: value of 5000 characters"),
    ("plant.seed=" + "[" * 3000, "--set: plant.seed: value nested too deeply"),
    ("run.seed=-1", "--set: run.seed: must be within"),
    ("run.max_move_s=1e12", "--set: run.max_move_s: must be within (0, 60] s"),
    ("run.step_s=0.00001", "--set: run.max_move_s: 3 s at step_s 1e-05 s is 3e+05"),  # still fine: no error
    ("experiment.payloads_kg=[nan]", "--set: experiment.payloads_kg: entry 1 must be finite"),
    ("load.payload_kg=true", "--set: load.payload_kg: must be a number, got True"),
    ("plant.delta_roll_side2_mm=inf", "--set: plant.delta_roll_side2_mm: must be finite"),
])
def test_set_examples(override, needle):
    if "3e+05" in needle:  # 3e5 steps are within the 1e6 bound: accepted
        assert parse_scenario(CAMPAIGN, "s.toml", [override]).run["step_s"] == 1e-5
        return
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(CAMPAIGN, "s.toml", [override])
    assert str(exc.value).startswith(needle), str(exc.value)


def test_cli_refuses_hostile_scenarios_before_anything_runs(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(CAMPAIGN + '[experiment]\ncontrollers = [["linear"]]\n')
    proc = run_twin("run", p, "--out", tmp_path / "o", "--set", "plant.seed=4294967296")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{p}:4: experiment.controllers: entry 1 must be a string" in proc.stderr
    p.write_text(CAMPAIGN)
    proc = run_twin("campaign", p, "--out", tmp_path / "o", "--set", "plant.seed=4294967296")
    assert proc.returncode == 2 and "--set: plant.seed: must be within [0, 2147483647]" in proc.stderr
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (2 << 20))
    proc = run_twin("run", big, "--out", tmp_path / "o")
    assert proc.returncode == 2 and f"{big}: " in proc.stderr and "at most 1048576 bytes" in proc.stderr
    assert not (tmp_path / "o").exists()


# -- CLI numbers ---------------------------------------------------------------------------------------------------
OPTIONS = [("analyze", "--stroke-step"), ("analyze", "--bound"), ("analyze", "--mc-tables"), ("analyze", "--seed"),
           ("design", "--runs"), ("design", "--factors"), ("identify", "--L4"), ("identify", "--L5"),
           ("sweep", "--samples"), ("sweep", "--workers")]


@FAST
@given(st.sampled_from(OPTIONS), st.one_of(_numbers.map(str), st.text(max_size=12)))
def test_cli_numbers_are_bounded(option, text):
    command, flag = option
    argv = [command, *(["x.csv"] if command == "identify" else []), f"{flag}={text}"]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2 and f"argument {flag}" in err.getvalue(), err.getvalue()
            return
    value = getattr(args, flag.lstrip("-").replace("-", "_"))
    assert LIMITS[f"{command} {flag}"].problem(value) is None and math.isfinite(value)


@pytest.mark.parametrize("argv, needle", [
    (["analyze", "--stroke-step", "1e-9"], "--stroke-step: must be within [0.05, 5] mm"),
    (["analyze", "--stroke-step", "0"], "--stroke-step: must be within"),
    (["analyze", "--stroke-step", "-1"], "--stroke-step: must be within"),
    (["analyze", "--bound", "nan"], "--bound: must be finite"),
    (["design", "--runs", "100000"], "--runs: must be within [2, 1000]"),
    (["design", "--runs", "1000", "--factors", "3"], "the generator search would take 6e+10 operations"),
    (["identify", str(DATA / "identification_experiments.csv"), "--L5", "-50"], "--L5: must be within [50, 1000] mm"),
])
def test_cli_number_examples(argv, needle):
    proc = run_twin(*argv)
    assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


# -- identify CSV ------------------------------------------------------------------------------------------------
def _rows():
    return list(csv.reader(PAPER_CSV.splitlines()))


def _write(path, rows):
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    path.write_text(buf.getvalue())


def _identify(path, *extra):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["identify", str(path), "--json", *extra])
    return code, out.getvalue(), err.getvalue()


_cells = st.one_of(_numbers.map(repr), st.sampled_from(["", " ", "nan", "inf", "-inf", "1e308", "5000", "pitch",
                                                        "roll", "0x10", "1_0", "x" * 200]),
                   st.text(max_size=10))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_identify_csv_mutations(tmp_path, data):
    rows = _rows()
    op = data.draw(st.sampled_from(["cell", "cell", "dup_column", "drop_rows", "same_pose"]))
    if op == "cell":
        for _ in range(data.draw(st.integers(1, 3))):
            r = data.draw(st.integers(1, len(rows) - 1))
            c = data.draw(st.integers(0, len(rows[0]) - 1))
            rows[r][c] = data.draw(_cells)
    elif op == "dup_column":
        c = data.draw(st.integers(0, len(rows[0]) - 1))
        rows = [row + [row[c]] for row in rows]
    elif op == "drop_rows":
        keep = data.draw(st.integers(1, 6))
        rows = rows[:1] + data.draw(st.permutations(rows[1:]))[:keep]
    else:
        r = data.draw(st.integers(1, len(rows) - 1))
        rows = rows[:1] + [rows[r]] * data.draw(st.integers(2, 30))
    p = tmp_path / f"m{data.draw(st.integers(0, 10**6))}.csv"
    _write(p, rows)
    code, out, err = _identify(p)
    assert code in (0, 2), (code, err)
    if code == 2:
        assert str(p) in err and ("row" in err or "not identifiable" in err or "rows" in err), err
        return
    res = json.loads(out)
    assert all(math.isfinite(x) for x in res["std_err_mm"]) and all(math.isfinite(x) for ci in res["ci95_mm"]
                                                                    for x in ci)
    assert all(math.isfinite(v) for v in res["r2"].values())
    loaded = load_identification_csv(p)   # what was fitted is inside the mechanism
    for col in ("target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad"):
        assert abs(getattr(loaded, col)).max() <= math.radians(5.5) + 1e-12
    for layer, lo, hi in (("pitch", 155.1, 204.8), ("roll", 130.3, 179.9)):
        s = loaded.stroke_mm[loaded.layer == layer]
        assert s.size == 0 or (lo - 1e-9 <= s.min() and s.max() <= hi + 1e-9)


def _refused(tmp_path, rows, needle, *extra):
    p = tmp_path / "x.csv"
    _write(p, rows)
    code, _, err = _identify(p, *extra)
    assert code == 2 and str(p) in err and needle in err, err
    return err


def test_identify_refuses_unreadable_paths(tmp_path):
    for path, needle in ((tmp_path / ("a" * 5000 + ".csv"), "cannot read: File name too long"),
                         (tmp_path, "Is a directory")):
        code, _, err = _identify(path)
        assert code == 2 and needle in err, err


def test_identify_refuses_impossible_rows(tmp_path):
    rows = _rows()
    rows[3][6] = "5000"
    _refused(tmp_path, rows, "row 4, column stroke_mm: 5000 mm is outside the pitch cylinder's range")
    rows[3][6] = "1e308"
    _refused(tmp_path, rows, "row 4, column stroke_mm: 1e+308 mm is outside")
    rows = _rows()
    rows[5][4] = "0.2"
    _refused(tmp_path, rows, "row 6, column actual_pitch_rad: 0.2 rad (11.46 deg) is beyond the working range")


def test_identify_refuses_duplicated_columns_and_huge_fields(tmp_path):
    rows = [row + [row[6]] for row in _rows()]
    _refused(tmp_path, rows, "row 1: column 'stroke_mm' given more than once (columns 7 and 8)")
    rows = _rows()
    rows[2][1] = "x" * 200_000
    _refused(tmp_path, rows, "row 3: field larger than field limit")


def test_identify_says_not_identifiable(tmp_path):
    rows = _rows()
    err = _refused(tmp_path, rows[:1] + [rows[3]] * 20, "not identifiable: the 20 pitch rows have 1 distinct pose")
    assert "CI" not in err
    _refused(tmp_path, rows[:1] + [rows[3]] * 5 + [rows[4]] * 5, "not identifiable: 2 distinct poses")


def test_identify_fit_refuses_a_singular_jacobian():
    """Rows whose strokes do not depend on Δr (far beyond any real table: L5 huge makes Δr5 invisible) are
    refused by the condition number, not printed with intervals."""
    import numpy as np
    from twin.core.identify import IdentificationData, NotIdentifiable, fit

    n = 12
    x = np.linspace(-0.08, 0.08, n)
    data = IdentificationData(np.array(["pitch"] * n), x, np.zeros(n), x, np.zeros(n), 180.0 + 280.0 * x)
    with pytest.raises(NotIdentifiable, match="not identifiable"):
        fit(data, L4_mm=132.4, L5_mm=1e12)


def test_limits_table_in_docs_is_generated_from_the_code():
    page = (ROOT / "docs" / "reliability.md").read_text(encoding="utf-8")
    assert limits_markdown() in page
    assert page.index("## Limits") > page.index("## Stops, disks, logs and sweeps")


def test_the_fmus_hold_the_extremes_the_limits_allow(tmp_path):
    """A corner of docs/reliability.md "Limits" runs on the real FMUs (the FMU Integer takes seed 2^31 − 1, the plant stays
    defined at |δ| = 5 mm, L = 50 mm, the largest payload on the softest allowed support)."""
    scen = tmp_path / "c.toml"
    scen.write_text('name = "corner"\nkind = "trajectory"\n[run]\nstep_s = 0.01\nseed = 2147483647\n'
                    '[plant]\nseed = 2147483647\ndelta_pitch_side1_mm = -5.0\ndelta_pitch_side2_mm = 5.0\n'
                    'delta_roll_side2_mm = -5.0\nL4_mm = 50.0\nL5_mm = 1000.0\npulleys_per_side = 16\n'
                    'contact_stiffness_N_per_mm = 1000.0\nincl_noise_deg = 0.5\nincl_bias_roll_deg = -2.0\n'
                    '[load]\npayload_kg = 5000.0\n[experiment]\npoints = [[0.0, 2.0, -1.0], [1.0, -1.0, 2.0]]\n')
    proc = run_twin("run", scen, "--out", tmp_path / "out", "--json", "--no-log")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["status"] == "ok"
