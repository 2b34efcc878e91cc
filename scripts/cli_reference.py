#!/usr/bin/env python3
"""Write docs/cli.md, the reference of every `twin` command and option, from the argparse parser itself.

    python3 scripts/cli_reference.py            # rewrite docs/cli.md
    python3 scripts/cli_reference.py --check    # exit 1 if docs/cli.md is not what the parser gives now

Each option is documented once, in its `help=` text in twin/cli/; this page only lays them out.
tests/test_docs.py fails when the page and the parser disagree.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "cli.md"


def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name) or "", sub


def _usage(parser: argparse.ArgumentParser) -> str:
    formatter = argparse.HelpFormatter(parser.prog, width=100)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups, prefix="")
    return formatter.format_help().strip()


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _option_rows(parser: argparse.ArgumentParser) -> list[str]:
    rows = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.option_strings:
            name = ", ".join(f"`{o}`" for o in action.option_strings)
            if action.nargs != 0:
                name += f" `{action.metavar or action.dest.upper()}`"
        else:
            name = f"`{action.metavar or action.dest}`"
        helptext = (action.help or "") % {"default": action.default, "prog": parser.prog} if action.help else ""
        default = action.default
        extra = ""
        if action.option_strings and action.nargs != 0 and default not in (None, [], argparse.SUPPRESS):
            extra = "" if "default" in helptext else f" (default: `{default}`)"
        if action.choices and not isinstance(action, argparse._SubParsersAction):
            extra += " (one of " + ", ".join(f"`{c}`" for c in action.choices) + ")"
        rows.append(f"| {name} | {_cell(helptext + extra)} |")
    return rows


def _section(parser: argparse.ArgumentParser, title: str, helptext: str, level: int) -> list[str]:
    lines = [f"{'#' * level} `{title}`", ""]
    if helptext:
        lines += [_cell(helptext), ""]
    lines += ["```", _usage(parser), "```", ""]
    rows = _option_rows(parser)
    if rows:
        lines += ["| argument | meaning |", "|---|---|", *rows, ""]
    for name, sub_help, sub in _subparsers(parser):
        lines += _section(sub, f"{title} {name}", sub_help, level + 1)
    return lines


def render() -> str:
    sys.path.insert(0, str(ROOT))
    from twin.cli import build_parser

    parser = build_parser()
    parser.prog = "twin"
    lines = ["# `twin` command reference", "",
             "Generated from the argparse parser by `python3 scripts/cli_reference.py`; do not edit by hand "
             "(tests/test_docs.py checks that it is current). Exit codes: 0 success, 2 bad input, 1 failure.", ""]
    for name, sub_help, sub in _subparsers(parser):
        lines += _section(sub, f"twin {name}", sub_help, 2)
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args()
    text = render()
    if args.check:
        if not OUT.exists() or OUT.read_text(encoding="utf-8") != text:
            print(f"{OUT.relative_to(ROOT)} is not current: run python3 scripts/cli_reference.py", file=sys.stderr)
            return 1
        return 0
    tmp = OUT.with_suffix(".md.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(OUT)
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
