"""What every TOML input file of the runner shares (scenarios, table files, sweeps, OPC UA node maps): reading
one within ``MAX_FILE_BYTES`` (``read_input_text``) and parsing it (``parse_toml``), the error that names file,
key and line (``ScenarioError``), finding a key's line in the text (``line_of``, ``array_table_line``), a
documented bound of one number (``Limit``) and a user value shortened for a message (``show``). Imports nothing
of the runner: ``scenario`` and ``table_file`` both build on it.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from ...errors import InputError

#: A TOML input file (scenario, table file, sweep, node map) larger than this is refused before parsing [bytes].
MAX_FILE_BYTES = 1 << 20


@dataclass(frozen=True)
class Limit:
    """A documented bound of one number: ``lo`` … ``hi`` (``lo`` itself excluded when ``lo_open``)."""

    lo: float
    hi: float
    unit: str = ""
    why: str = ""
    lo_open: bool = False

    def text(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        def fmt(x):
            return str(x) if isinstance(x, int) else f"{x:g}"

        return f"{'(' if self.lo_open else '['}{fmt(self.lo)}, {fmt(self.hi)}]{u}"

    def problem(self, value) -> str | None:
        """None when ``value`` is a finite number within the bound, else the message."""
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be finite, got {value!r}"
        ok = (value > self.lo if self.lo_open else value >= self.lo) and value <= self.hi
        return None if ok else f"must be within {self.text()}, got {show(value)}"


def show(value, width: int = 40) -> str:
    """repr() of a user value, shortened (an integer of 5000 digits must not flood the message)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**18:
        return f"an integer of {len(str(abs(value))) if abs(value) < 10**4000 else 'over 4000'} digits"
    text = repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


class ScenarioError(InputError, ValueError):
    """A scenario problem; str() is 'FILE:LINE: KEY: message'."""

    def __init__(self, source: str, key: str, line: int | None, message: str):
        self.source, self.key, self.line, self.message = source, key, line, message
        where = f"{source}:{line}" if line else source
        super().__init__(f"{where}: {key}: {message}" if key else f"{where}: {message}")


def line_of(text: str, section: str, key: str | None) -> int | None:
    """1-based line of ``key`` inside ``[section]`` (or of the section header when key is None)."""
    lines = text.splitlines()
    current = ""
    header_line = None
    for i, raw in enumerate(lines, start=1):
        s = raw.strip()
        m = re.match(r"^\[\s*([A-Za-z0-9_.-]+)\s*\]", s)
        if m:
            current = m.group(1)
            if current == section:
                header_line = i
                if key is None:
                    return i
            continue
        if current == section and key is not None:
            if re.match(rf'^["\']?{re.escape(key)}["\']?\s*=', s):
                return i
    if key is not None and header_line is None and section:  # dotted keys (run.seed = 1), inline tables
        k, sec = re.escape(key), re.escape(section)
        for pattern in (rf'^\s*["\']?{sec}["\']?\s*\.\s*["\']?{k}["\']?\s*=',
                        rf'^\s*["\']?{sec}["\']?\s*=.*[{{,\s]["\']?{k}["\']?\s*=',
                        rf'(^|[.{{,\s])["\']?{k}["\']?\s*='):
            for i, raw in enumerate(lines, start=1):
                if re.search(pattern, raw):
                    return i
    return header_line


def array_table_line(text: str, table: str, index: int, key: str | None) -> int | None:
    """Line of ``key`` in the index-th ``[[table]]`` of a TOML text (or of that table's header; None if absent)."""
    seen, in_it, header = -1, False, None
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if s.startswith("[[") and s.rstrip("]").strip("[ ").strip() == table:
            seen += 1
            in_it = seen == index
            if in_it:
                header = i
                if key is None:
                    return i
            continue
        if s.startswith("["):
            in_it = False
            continue
        if in_it and key is not None and re.match(rf'^["\']?{re.escape(key)}["\']?\s*=', s):
            return i
    return header


def nesting_line(text: str, depth_limit: int = 100) -> int | None:
    """Line where brackets/braces first nest deeper than ``depth_limit`` (approximate: strings not skipped)."""
    depth = 0
    for i, line in enumerate(text.splitlines(), start=1):
        for ch in line:
            depth += 1 if ch in "[{" else -1 if ch in "]}" else 0
            if depth > depth_limit:
                return i
    return None


def parse_toml(text: str, source: str, what: str) -> dict:
    """The TOML ``text`` of ``what`` ("a scenario", "a table file", …) from ``source`` as a dict; ScenarioError
    naming the line where it can (a syntax error, nesting over 100 deep, an integer of more than 4000 digits)."""
    if len(text) > MAX_FILE_BYTES:
        raise ScenarioError(source, "", None, f"{len(text)} characters; {what} is at most {MAX_FILE_BYTES} bytes")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ScenarioError(source, "", int(m.group(1)) if m else None, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(source, "", nesting_line(text), "not valid TOML: nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:
        m = re.search(r"\d{4000,}", text)
        if m:
            raise ScenarioError(source, "", text.count("\n", 0, m.start()) + 1,
                                "not valid TOML: an integer of more than 4000 digits") from None
        raise ScenarioError(source, "", None, f"not valid TOML: {show(str(exc), 200)}") from None


def read_input_text(path: Path, what: str) -> str:
    """The UTF-8 text of a TOML input file (``what``: "a scenario", "a table file"), at most MAX_FILE_BYTES;
    ScenarioError naming the file otherwise."""
    try:
        if path.is_file() and path.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError(str(path), "", None, f"{path.stat().st_size} bytes; {what} is at most "
                                f"{MAX_FILE_BYTES} bytes")
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(str(path), "", None, f"cannot read: {exc.strerror or exc}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(str(path), "", None, f"not UTF-8 text: {exc}") from None
