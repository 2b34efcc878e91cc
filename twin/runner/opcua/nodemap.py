"""The node map of ``twin shadow --opcua``: which OPC UA node holds which record column (``NODES.toml``).

```toml
[nodes]                                   # every column of the record (docs/beside-a-real-table.md)
len_pitch_side1_mm = "ns=2;s=Line3.Table.Cyl1.Length"   # or "nsu=<namespace URI>;s=…", "ns=2;i=1042", "i=…"
...
pitch_measured_deg = "ns=2;s=Line3.Table.Incl.Pitch"
# time_s = "ns=2;s=Line3.Table.Time"      # optional: else time_s is the SourceTimestamp from the first sample on

[sampling]                                # optional
rate_hz = 100                             # the controller's sample rate; else the first interval of the stream
```

Node ids use OPC UA's string form (Part 6 §5.3.1.10): ``ns=<index>;`` or ``nsu=<namespace URI>;`` (resolved
against the server's namespace array once connected), then ``i=<number>``, ``s=<string>``, ``g=<GUID>`` or
``b=<base64>``. Every problem raises ``DataError`` as 'FILE:LINE: key: message', before any connection; the
checks against the server (the node exists, is a variable of type Double or Float) are ``client.check_nodes``.
"""
from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..field.shadow import RECORD_COLUMNS
from ..inputs.data import DataError

#: the columns a node map must give (time_s is optional: the SourceTimestamp stands for it)
REQUIRED_COLUMNS = tuple(c for c in RECORD_COLUMNS if c != "time_s")
_NODE_ID = re.compile(r"^(?:ns=(?P<ns>\d{1,5});|nsu=(?P<nsu>[^;]{1,400});)?(?P<kind>[isgb])=(?P<ident>.+)$", re.S)


@dataclass(frozen=True)
class NodeRef:
    """One column's node: its id as written, the namespace (index, or URI to resolve), the identifier."""

    column: str
    text: str
    namespace_index: int | None
    namespace_uri: str | None
    kind: str                   # i, s, g or b
    identifier: str


@dataclass(frozen=True)
class NodeMap:
    """The columns' nodes (``RECORD_COLUMNS`` order, time_s first when mapped) and the declared sample rate."""

    nodes: tuple
    rate_hz: float | None
    source: str

    @property
    def columns(self) -> tuple:
        return tuple(n.column for n in self.nodes)

    def node(self, column: str) -> NodeRef | None:
        return next((n for n in self.nodes if n.column == column), None)


def _line(text: str, section: str, key: str | None) -> int | None:
    """1-based line of ``key`` in ``[section]`` (of the header when key is None)."""
    current = None
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        m = re.match(r"^\[\s*([A-Za-z0-9_.-]+)\s*\]", s)
        if m:
            current = m.group(1)
            if current == section and key is None:
                return i
            continue
        if current == section and key is not None and re.match(rf"^\"?{re.escape(key)}\"?\s*=", s):
            return i
    return None


def _error(source, text, section, key, message) -> DataError:
    line = _line(text, section, key)
    where = f"{source}:{line}" if line else source
    return DataError(f"{where}: {f'{section}.{key}' if key else section}: {message}")


def parse_node_id(text: str) -> tuple[int | None, str | None, str, str]:
    """(namespace index, namespace URI, kind, identifier) of a node id string; ValueError when it is none."""
    from ..inputs.scenario import LIMITS

    lim = LIMITS["shadow --opcua: node id"]
    if not isinstance(text, str) or not lim.lo <= len(text) <= lim.hi:
        raise ValueError(f"must be a node id string of {lim.lo:g} to {lim.hi:g} characters")
    m = _NODE_ID.match(text.strip())
    if m is None or not text.isprintable():
        raise ValueError(f"{text!r} is not a node id (ns=<index>;s=<name>, ns=<index>;i=<number>, nsu=<URI>;s=…)")
    kind, ident = m["kind"], m["ident"]
    if kind == "i" and not (ident.isdigit() and int(ident) < 2**32):
        raise ValueError(f"{text!r}: a numeric identifier i= must be an integer in [0, 2^32)")
    ns = int(m["ns"]) if m["ns"] is not None else (None if m["nsu"] else 0)
    if ns is not None and ns > 65535:
        raise ValueError(f"{text!r}: namespace index {ns} is beyond 65535")
    return ns, m["nsu"], kind, ident


def parse_nodes(text: str, source: str = "<string>") -> NodeMap:
    """Parse and check a node map's TOML text."""
    from ..inputs.scenario import LIMITS

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise DataError(f"{source}:{m.group(1) if m else '?'}: not valid TOML: {exc}") from None
    except (RecursionError, ValueError) as exc:
        raise DataError(f"{source}: not valid TOML: {str(exc)[:200]}") from None
    for key, value in data.items():
        if key not in ("nodes", "sampling"):
            raise _error(source, text, key if isinstance(value, dict) else "", None if isinstance(value, dict)
                         else key, "unknown; a node map has the sections [nodes] and [sampling]")
        if not isinstance(value, dict):
            raise _error(source, text, "", key, f"must be a [{key}] table")
    nodes = data.get("nodes")
    if nodes is None:
        raise DataError(f"{source}: missing section [nodes] (a node id per record column: "
                        f"{', '.join(RECORD_COLUMNS)})")
    refs = []
    for col, value in nodes.items():
        if col not in RECORD_COLUMNS:
            raise _error(source, text, "nodes", col, f"not a record column; the columns: {', '.join(RECORD_COLUMNS)}")
        try:
            ns, nsu, kind, ident = parse_node_id(value)
        except ValueError as exc:
            raise _error(source, text, "nodes", col, str(exc)) from None
        refs.append(NodeRef(col, value.strip(), ns, nsu, kind, ident))
    count = LIMITS["shadow --opcua: nodes"]
    if not count.lo <= len(nodes) <= count.hi:
        raise _error(source, text, "nodes", None, f"{len(nodes)} entries; a node map has {count.text()} (the "
                     f"record's columns)")
    missing = [c for c in REQUIRED_COLUMNS if c not in nodes]
    if missing:
        raise _error(source, text, "nodes", None, f"missing column(s) {', '.join(missing)}")
    seen = {}
    for r in refs:
        key = (r.namespace_index, r.namespace_uri, r.kind, r.identifier)
        if key in seen:
            raise _error(source, text, "nodes", r.column, f"{r.text} is also the node of {seen[key]}")
        seen[key] = r.column
    order = {c: i for i, c in enumerate(RECORD_COLUMNS)}
    refs.sort(key=lambda r: order[r.column])
    rate = None
    sampling = data.get("sampling", {})
    for key, value in sampling.items():
        if key != "rate_hz":
            raise _error(source, text, "sampling", key, "unknown key; [sampling] takes rate_hz")
        lim = LIMITS["shadow --opcua: rate_hz"]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _error(source, text, "sampling", key, f"must be a number, got {value!r}")
        if (msg := lim.problem(float(value))):
            raise _error(source, text, "sampling", key, msg)
        rate = float(value)
    return NodeMap(tuple(refs), rate, source)


def load_nodes(path) -> NodeMap:
    """A node map from a TOML file (at most the scenario files' size)."""
    from ..inputs.toml_text import ScenarioError, read_input_text

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        text = read_input_text(path, "a node map")
    except ScenarioError as exc:
        raise DataError(str(exc)) from None
    return parse_nodes(text, str(path))
