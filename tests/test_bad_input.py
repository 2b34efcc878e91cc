"""Anything a user types or hands over gets a clear refusal, never a traceback."""
import io
import contextlib

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from twin.cli import main
from twin.runner.inputs.scenario import ScenarioError, load_scenario, parse_scenario

from conftest import ROOT, run_twin

GOOD = (ROOT / "scenarios" / "campaign.toml").read_text()


def _parse_or_refuse(text):
    try:
        parse_scenario(text, "fuzz.toml")
    except ScenarioError as exc:
        assert str(exc).startswith("fuzz.toml")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=400))
def test_scenario_parser_random_text(text):
    _parse_or_refuse(text)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_scenario_parser_mutated_valid_file(data):
    text = GOOD
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text)))
        op = data.draw(st.sampled_from(["insert", "delete", "replace"]))
        chunk = data.draw(st.text(alphabet="[]=\"',.0123456789-eE abcdfgiklmnoprstuvxyz_\n#", min_size=1, max_size=8))
        if op == "insert":
            text = text[:i] + chunk + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + len(chunk):]
        else:
            text = text[:i] + chunk + text[i + len(chunk):]
    _parse_or_refuse(text)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_scenario_loader_random_bytes(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("fz") / "s.toml"
    p.write_bytes(blob)
    try:
        load_scenario(p)
    except ScenarioError as exc:
        assert str(p) in str(exc)


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=2000))
def test_identify_refuses_random_csv_and_mcap(tmp_path_factory, blob):
    d = tmp_path_factory.mktemp("id")
    for name in ("x.csv", "x.mcap"):
        p = d / name
        p.write_bytes(blob)
        code, _, err = _cli("identify", p)
        assert code == 2 and str(p) in err


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=3000), st.booleans())
def test_verify_refuses_random_files(tmp_path_factory, blob, with_magic):
    p = tmp_path_factory.mktemp("vf") / "x.mcap"
    p.write_bytes((b"\x89MCAP0\r\n" if with_magic else b"") + blob)
    code, out, _ = _cli("verify", p)
    assert code == 1 and "verdict: FAILED" in out


def test_cli_level_no_traceback_for_hostile_files(tmp_path):
    for i, blob in enumerate([b"\x00\xff" * 50, b"[run]\nseed = 1e999\n", b"name = 1\nkind = []\n"]):
        p = tmp_path / f"h{i}.toml"
        p.write_bytes(blob)
        proc = run_twin("run", p, "--out", tmp_path / "o")
        assert proc.returncode == 2 and "Traceback" not in proc.stderr and str(p) in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["../evil", ".hidden", "a/b", "-x", "x" * 65])
def test_run_names_cannot_leave_the_output_folder(name):
    with pytest.raises(ScenarioError, match="name"):
        parse_scenario(f'name = "{name}"\nkind = "identification"\n', "n.toml")


def test_verify_recover_must_not_overwrite_the_log(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    code, _, err = _cli("verify", p, "--recover", p)
    assert code == 2 and "new file" in err
