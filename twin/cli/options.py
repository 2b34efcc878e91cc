"""What several commands of ``twin`` share: the exit codes, the refusal ``BadInput`` (exit 2), JSON printing,
``--table FILE``, the table model of ``--identified``/``--delta-r4``/``--delta-r5``, ``--sign-key`` and the
argparse types of the options that are checked before any work."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import InputError

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT = 0, 1, 2


class BadInput(InputError):
    """A refusal of the command line itself (an option, a combination of options): exit 2, like every
    ``InputError`` of the library."""


def print_json(obj) -> None:
    from ..log.safetext import json_default, texts

    print(json.dumps(texts(obj), indent=2, default=json_default))


def table_option(args):
    """The table of ``--table FILE`` (exit 2 naming FILE:LINE: key on a bad file), or None when not given."""
    path = getattr(args, "table", None)
    if path is None:
        return None
    from ..runner.inputs.table_file import load_table

    return load_table(Path(path))


def table_or_default(args):
    from ..runner.inputs.table_file import default_table

    return table_option(args) or default_table()


def sign_key(args):
    """The private key of ``--sign-key`` (checked before any work: exit 2 when unusable), or None."""
    if not getattr(args, "sign_key", None):
        return None
    if getattr(args, "no_log", False):
        raise BadInput("--sign-key signs the log; it cannot go with --no-log")
    from ..log.signing import SigningError, load_private_key

    try:
        load_private_key(Path(args.sign_key))
    except SigningError as exc:
        raise BadInput(f"--sign-key {exc}") from None
    return Path(args.sign_key)



def realtime_factor(text: str) -> float:
    """``--realtime [FACTOR]``: a number within the pacer's bounds."""
    from ..cosim.pacing import MAX_FACTOR, MIN_FACTOR

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not MIN_FACTOR <= value <= MAX_FACTOR:
        raise argparse.ArgumentTypeError(f"must be within [{MIN_FACTOR:g}, {MAX_FACTOR:g}], got {text}")
    return value



def serve_address(text: str) -> str:
    """``--serve [ADDR]``: PORT, HOST or HOST:PORT (checked here, used by the live stream)."""
    from ..log.rerun.live import parse_serve_address

    if text:
        try:
            parse_serve_address(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix("--serve: ")) from None
    return text


def rerun_url(text: str) -> str:
    if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a Rerun gRPC URL (rerun+http://HOST:PORT/proxy)")
    return text


def positive_hz(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 < value <= 10000:
        raise argparse.ArgumentTypeError(f"must be within (0, 10000] Hz, got {text}")
    return value



def bounded(option: str, kind=float):
    """argparse type: a number within ``LIMITS[option]`` (finite; bounds in README "Limits"), else exit 2 naming
    the option."""
    from ..runner.inputs.scenario import LIMITS

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            shown = repr(text) if len(text) <= 40 else repr(text[:37]) + "..."
            raise argparse.ArgumentTypeError(f"{shown} is not {'an integer' if kind is int else 'a number'}") from None
        if (msg := LIMITS[option].problem(value)):
            raise argparse.ArgumentTypeError(msg)
        return value

    return parse


# -- the table model of twin commands, shadow and serve (issue 16) ---------------------------------------------
def table_model(args):
    from ..runner.field.identified import TableModel

    if args.identified and (args.delta_r4 is not None or args.delta_r5 is not None):
        raise BadInput("give --identified or --delta-r4/--delta-r5, not both")
    table = table_or_default(args)
    if args.identified:
        return TableModel.from_identification(Path(args.identified), table)
    import math

    values = {}
    for key in ("delta_r4", "delta_r5"):
        v = getattr(args, key)
        if v is not None and not (math.isfinite(v) and abs(v) <= 5.0):
            raise BadInput(f"--{key.replace('_', '-')}: {v!r} must be a finite side difference within ±5 mm")
        values[f"{key}_mm"] = float(v or 0.0)
    return TableModel.given(table, **values)


def existing_file(text: str) -> Path:
    """The path of a file a command reads (a log, a record), or exit 2: ``PATH: no such file``."""
    path = Path(text)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    return path


def checked(option: str, value, limit_key: str):
    """``value`` of ``option`` within ``LIMITS[limit_key]`` (README "Limits"), else exit 2 naming the option."""
    from ..runner.inputs.scenario import LIMITS

    if (msg := LIMITS[limit_key].problem(value)):
        raise BadInput(f"{option}: {msg}")
    return value


def live_sink(args):
    """Where ``--live`` / ``--connect URL`` / ``--serve [ADDR]`` stream (twin run, campaign, shadow): one of
    --connect and --serve, ``--serve-linger`` within [0, 3600] s, a usable address; else exit 2."""
    from ..runner.live.live import choose_sink

    if args.connect and args.serve is not None:
        raise BadInput("--connect and --serve: give one (a running viewer's URL, or serve one)")
    if not 0 <= args.serve_linger <= 3600:
        raise BadInput(f"--serve-linger must be within [0, 3600] s, got {args.serve_linger}")
    try:
        return choose_sink(args.connect, args.serve or None, args.serve is not None)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def shadow_settings(args):
    """The drift detector's settings of ``twin shadow`` (``--drift-mm``, ``--window``, ``--settle-tol-mm``,
    ``--dwell-s``, ``--block-s``), checked (exit 2 naming the option); ``twin shadow --opcua`` shares them."""
    from ..runner.field.shadow import ShadowSettings

    settings = ShadowSettings(args.drift_mm, args.window, args.settle_tol_mm, args.dwell_s, args.block_s)
    try:
        settings.check()
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    return settings
