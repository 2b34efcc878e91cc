import pytest

from twin.runner.inputs.scenario import ScenarioError, load_scenario, parse_scenario

from conftest import ROOT, run_twin

GOOD = """name = "t"
kind = "uniform_design"

[run]
seed = 3

[plant]
delta_pitch_side2_mm = -0.3

[experiment]
runs = 5
payloads_kg = [0.0]
controllers = ["linear"]
"""


def test_shipped_scenarios_are_valid():
    for f in sorted((ROOT / "scenarios").glob("*.toml")):
        if f.name.startswith("sweep_"):  # sweep files have their own schema (tests/test_sweep.py)
            continue
        s = load_scenario(f)
        assert s.name and s.kind


def test_defaults_filled_and_overrides_applied():
    s = parse_scenario(GOOD, "g.toml", ["plant.delta_roll_side2_mm=-0.4", "experiment.runs=7", "run.seed=9"])
    assert s.plant["delta_pitch_side2_mm"] == -0.3 and s.plant["delta_roll_side2_mm"] == -0.4
    assert s.experiment["runs"] == 7 and s.run["seed"] == 9 and s.run["step_s"] == 0.001
    assert s.plant_params().delta_r4_mm == pytest.approx(-0.3)


@pytest.mark.parametrize("mutate, key, line, needle", [
    (lambda t: t.replace("seed = 3", "sede = 3"), "run.sede", 5, "unknown key"),
    (lambda t: t.replace("seed = 3", "seed = \"three\""), "run.seed", 5, "must be an integer"),
    (lambda t: t.replace("runs = 5", "runs = 1"), "experiment.runs", 11, "within"),
    (lambda t: t.replace('["linear"]', '["lienar"]'), "experiment.controllers", 13, "unknown controller"),
    (lambda t: t.replace("[plant]", "[plnat]"), "plnat", 7, "unknown section"),
    (lambda t: t.replace('kind = "uniform_design"', 'kind = "uniform"'), "kind", 2, "unknown kind"),
    (lambda t: t.replace('name = "t"\n', ""), "name", None, "missing"),
    (lambda t: t + "\n[load]\npayload_kg = -5\n", "load.payload_kg", 16, "within [0, 5000] kg"),
    (lambda t: t.replace("runs = 5", "points = []"), "experiment.points", 11, "not used by kind"),
])
def test_errors_name_file_key_and_line(mutate, key, line, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(mutate(GOOD), "g.toml")
    e = exc.value
    assert e.key == key and e.line == line and e.source == "g.toml"
    assert needle in str(e) and str(e).startswith("g.toml")


def test_toml_syntax_error_has_line():
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(GOOD.replace("seed = 3", "seed = = 3"), "g.toml")
    assert exc.value.line == 5


@pytest.mark.parametrize("item, needle", [
    ("plant.nope=1", "unknown key"), ("plant=1", "section.key=value"), ("run.seed=1.5", "integer"),
    ("experiment.points=[]", "not used"), ("foo.bar=1", "unknown section"),
])
def test_bad_set_overrides(item, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(GOOD, "g.toml", [item])
    assert needle in str(exc.value) and exc.value.source == "--set"


def test_bare_word_override():
    s = parse_scenario(GOOD.replace('kind = "uniform_design"', 'kind = "identification"').replace(
        "runs = 5\npayloads_kg = [0.0]\ncontrollers = [\"linear\"]\n", ""), "g.toml", ["controller.mode=nominal"])
    assert s.controller["mode"] == "nominal"


def test_cli_rejects_before_running(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("seed = 3", "seed = 3\nstpe_s = 0.001"))
    out = tmp_path / "out"
    proc = run_twin("run", bad, "--out", out)
    assert proc.returncode == 2 and "run.stpe_s" in proc.stderr and ":6:" in proc.stderr
    assert not out.exists()  # nothing ran, nothing written


def test_cli_refuses_unreachable_target(tmp_path):
    traj = tmp_path / "t.toml"
    traj.write_text('name = "t"\nkind = "trajectory"\n[controller]\nmode = "compensated"\ndelta_r4_mm = -0.25\n'
                    '[experiment]\npoints = [[0.0, 0.0, 5.0]]\n')
    proc = run_twin("run", traj, "--out", tmp_path / "o")
    assert proc.returncode == 2 and "beyond the stroke range" in proc.stderr and "roll" in proc.stderr
    traj.write_text('name = "t"\nkind = "trajectory"\n[experiment]\npoints = [[0.0, 6.0, 0.0]]\n')
    proc = run_twin("run", traj, "--out", tmp_path / "o")
    assert proc.returncode == 2 and "experiment.points" in proc.stderr and ":4:" in proc.stderr
