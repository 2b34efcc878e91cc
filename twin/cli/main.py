"""The ``twin`` parser and ``main()``: the commands of each group are added in the order of ``twin --help``, and
``main`` turns what a command raises into an exit code and one line on stderr, here only: 0 success; 2 bad input
(``twin.errors.InputError``: the library's refusals, the CLI's ``BadInput``, and argparse's usage errors); 1 a
failure (``twin.errors.RunError``, an OSError such as a full disk, a missing dependency, an interruption, or a
defect of twin, whose traceback only TWIN_DEBUG=1 shows)."""
from __future__ import annotations

import argparse
import os
import sys

from ..errors import InputError, RunError, TwinError
from . import experiments, field, fmu, logs, opcua, runs, sweep
from .options import EXIT_BAD_INPUT, EXIT_FAIL, EXIT_OK

#: the exit code of each kind of ``TwinError`` (twin/errors.py), first match wins; any other TwinError: 1
EXIT_CODES = ((InputError, EXIT_BAD_INPUT), (RunError, EXIT_FAIL))


def exit_code(exc: TwinError) -> int:
    """The exit code ``main`` gives ``exc``: 2 for a refusal of the input, 1 for a failure of the run."""
    return next((code for kind, code in EXIT_CODES if isinstance(exc, kind)), EXIT_FAIL)


class _Version(argparse.Action):
    """argparse's ``version`` action with the version looked up when ``--version`` is given, not when the parser
    is built: finding the installed distribution's metadata costs every other command ~30 ms."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from .. import __version__

        parser._print_message(f"twin {__version__}\n", sys.stdout)
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="twin", description="hltst-twin: digital twin of a heavy-load swing table")
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    experiments.add_parsers(sub)     # analyze, identify, design
    runs.add_parsers(sub)            # run, campaign
    logs.add_parsers(sub)            # verify, audit, replay
    sweep.add_parsers(sub)           # sweep
    logs.add_keygen_parser(sub)      # keygen
    sweep.add_bench_parser(sub)      # bench
    fmu.add_parsers(sub)             # fmu build
    field.add_parsers(sub)           # commands, validate, shadow (issue 16)
    opcua.add_parsers(sub)           # twin shadow --opcua, twin serve, twin rehearse
    return p


class _NamedStdout:
    """``sys.stdout`` whose write errors name it ("no space left on device while writing standard output")."""

    NAME = "standard output"

    def __init__(self, stream):
        self._stream = stream

    def _named(self, call, *args):
        try:
            return call(*args)
        except OSError as exc:
            if exc.filename is None:
                exc.filename = self.NAME
            raise

    def write(self, text):
        return self._named(self._stream.write, text)

    def flush(self):
        return self._named(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _silence_stdout() -> None:
    """Standard output failed: point it at /dev/null, so that the flush at exit does not fail again."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):   # not a file (a redirection inside Python)
        pass


def main(argv=None) -> int:
    from ..log.safetext import install_stream_errors

    install_stream_errors(sys.stdout, sys.stderr)   # a non-UTF-8 locale: escapes, never UnicodeEncodeError
    stdout = sys.stdout
    try:
        parser = build_parser()   # imports numpy (the table's defaults): a missing dependency is caught below
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # argparse exits 2 on bad usage
            return int(exc.code or 0)
        sys.stdout = _NamedStdout(stdout)
        code = args.func(args)
        sys.stdout.flush()   # what is still buffered fails here (a full disk behind `> FILE`), not at exit
        return code
    except TwinError as exc:   # a refusal of the input (exit 2) or a failure of the run (exit 1): one sentence
        print(f"twin: error: {exc}", file=sys.stderr)
        return exit_code(exc)
    except KeyboardInterrupt:
        print("twin: interrupted", file=sys.stderr)
        return EXIT_FAIL
    except BrokenPipeError:  # `twin … | head`: the reader left, nothing went wrong here
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except OSError as exc:  # a full disk, a read-only output folder, …: one sentence naming the file
        import errno

        from ..log.atomic import write_failure

        if exc.filename == _NamedStdout.NAME:
            _silence_stdout()
        if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.ETIMEDOUT):   # writes only
            print(f"twin: error: {write_failure(exc)}", file=sys.stderr)
        else:
            print(f"twin: error: {exc.filename or ''}{': ' if exc.filename else ''}{exc.strerror or exc}",
                  file=sys.stderr)
        return EXIT_FAIL
    except ImportError as exc:  # a dependency missing from this Python (or the FMU build's) is not a defect
        from ..runner.session.dependencies import dependency_problem

        if os.environ.get("TWIN_DEBUG"):
            raise
        problem = dependency_problem(exc)
        if problem is None:   # one of twin's own modules: a defect
            return _internal_error(exc)
        print(f"twin: error: {problem}", file=sys.stderr)
        return EXIT_FAIL
    except Exception as exc:  # a defect of ours: one sentence, the traceback only when asked for
        if os.environ.get("TWIN_DEBUG"):
            raise
        return _internal_error(exc)
    finally:
        sys.stdout = stdout


def _internal_error(exc: Exception) -> int:
    print(f"twin: internal error: {type(exc).__name__}: {exc} (a defect of twin; TWIN_DEBUG=1 shows the "
          f"traceback)", file=sys.stderr)
    return EXIT_FAIL

