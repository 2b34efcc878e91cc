"""CLI edges found by trying the commands of issues 14 and 16 as an adversary would: bounded before any work,
one clear sentence, never a traceback."""
import contextlib
import io

import pytest

from twin import cli
from twin.cli import experiments


def _main(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            code = exc.code
    return code, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("args, says", [
    (["commands", "--design", "100000"], "--design: must be within [2, 1000]"),
    (["commands", "--design", "1"], "--design: must be within [2, 1000]"),
    (["commands", "--pitch", "1e308", "--roll", "0"], "within ±90 deg"),
    (["commands", "--pitch", "nan", "--roll", "0"], "within ±90 deg"),
])
def test_commands_refuses_unbounded_targets_before_any_work(args, says):
    code, out, err = _main(*args)
    assert code == 2 and says in err and "Traceback" not in err


def test_replay_into_a_missing_folder_is_one_sentence(tmp_path):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")  # anything: the output folder is checked first only if the log reads
    code, out, err = _main("replay", log, "--save", tmp_path / "no" / "such" / "x.rrd")
    assert code == 2 and "Traceback" not in err


def test_a_defect_is_one_sentence_and_exit_1(monkeypatch):
    def broken(args):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(experiments, "cmd_design", broken)
    monkeypatch.delenv("TWIN_DEBUG", raising=False)
    code, out, err = _main("design", "--runs", "5")
    assert code == 1 and "internal error: ZeroDivisionError: boom" in err and "Traceback" not in err
