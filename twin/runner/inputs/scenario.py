"""Scenario files (TOML): schema, loading, ``--set`` overrides. Checked before any FMU is loaded.

Every problem raises ``ScenarioError`` naming the file, the key (``section.key``) and the line of the key in
the file (or ``--set`` for a command-line override). The schema is ``SCHEMA`` below; README "Scenarios"
documents it for users. Every number a user can give (scenario keys, list entries, trajectory points, fault
values, CLI options) has its bound in ``LIMITS``; bounds that involve several values are ``_check_together``.
README "Reliability" → "Limits" is generated from ``LIMITS`` (``limits_markdown``).
"""
from __future__ import annotations

import contextvars
import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ...core.control import CONTROLLERS
from ...core.geometry import ANGLE_LIMIT_RAD, G_M_PER_S2, PAPER_TABLE, PlantParams, TableSpec
from .toml_text import (MAX_FILE_BYTES, Limit, ScenarioError, array_table_line, line_of, parse_toml, read_input_text,
                        show)

KINDS = ("identification", "uniform_design", "trajectory", "campaign")
ANGLE_LIMIT_DEG = math.degrees(ANGLE_LIMIT_RAD)
#: The table a scenario is being checked against (its working range and rated payload bound the angles and
#: payloads; ``LIMITS`` gives the default table's bounds).
_TABLE = contextvars.ContextVar("scenario_table", default=PAPER_TABLE)


#: FMU Integer parameters are 32-bit signed (FMI 2.0 fmi2Integer): seeds are 0 … 2^31 − 1.
INT32_MAX = 2**31 - 1
#: Longest string value (description, --set value) [characters].
MAX_STRING_CHARS = 4096
#: Simulated steps per move (``run.max_move_s / run.step_s``) and per trajectory (its end time / step_s).
MAX_MOVE_STEPS = 1_000_000
MAX_TRAJECTORY_STEPS = 10_000_000
#: Support deflection under the largest payload of a scenario may not exceed this [mm] (the mechanism's
#: radius stays defined; the contour errors are bounded the same way).
MAX_DEFLECTION_MM = 5.0
#: Largest generator search of ``twin design`` (candidates × runs² × factors, candidates <= 20000; at most ~10 s).
MAX_DESIGN_WORK = 1e9


_MM5 = Limit(-5.0, 5.0, "mm", "contour error of one side; the mechanism stays defined")
_DR = Limit(-10.0, 10.0, "mm", "a side difference (two contour errors)")
_L = Limit(50.0, 1000.0, "mm", "groove spacing (Table 1: 132.4 / 250.9)")
_SEED = Limit(0, INT32_MAX, "", "a seed; FMU Integers are 32-bit signed")
_PAYLOAD = Limit(0.0, 5000.0, "kg", "2x the rated 2500 kg")

#: Every number a user can give, in one table: "section.key" (scenario), "--option" of a command (CLI),
#: "identify: column" (CSV rows). README "Limits" is generated from it (a test compares).
LIMITS = {
    "run.step_s": Limit(1e-5, 0.01, "s", "master step"),
    "run.seed": _SEED,
    "run.max_move_s": Limit(0.0, 60.0, "s", f"also max_move_s/step_s <= {MAX_MOVE_STEPS:g} steps", lo_open=True),
    "run.settle_velocity_mm_s": Limit(0.0, 100.0, "mm/s", "", lo_open=True),
    "run.settle_dwell_s": Limit(0.0, 10.0, "s", "and step_s <= settle_dwell_s < max_move_s", lo_open=True),
    "run.read_window_s": Limit(0.0, 10.0, "s", "", lo_open=True),
    "run.hold_s": Limit(0.0, 3600.0, "s", "trajectory end (last point + max(hold_s, 0.5)) <= 3600 s"),
    "run.pair_divergence_mm": Limit(0.0, 100.0, "mm", "", lo_open=True),
    "plant.delta_pitch_side1_mm": _MM5, "plant.delta_pitch_side2_mm": _MM5,
    "plant.delta_roll_side1_mm": _MM5, "plant.delta_roll_side2_mm": _MM5,
    "plant.L4_mm": _L, "plant.L5_mm": _L,
    "plant.contact_stiffness_N_per_mm": Limit(1e3, 1e9, "N/mm",
                                              f"and the deflection at the largest payload <= {MAX_DEFLECTION_MM:g} mm"),
    "plant.pulleys_per_side": Limit(1, 16, "", "FMU Integer"),
    "plant.incl_bias_pitch_deg": Limit(-2.0, 2.0, "deg"), "plant.incl_bias_roll_deg": Limit(-2.0, 2.0, "deg"),
    "plant.incl_noise_deg": Limit(0.0, 0.5, "deg"),
    "plant.incl_quantum_deg": Limit(0.0, 0.1, "deg", "below the 0.2 deg per mm of stroke the stuck detection uses"),
    "plant.seed": _SEED,
    "controller.delta_r4_mm": _DR, "controller.delta_r5_mm": _DR,
    "controller.offset_stroke4_mm": Limit(-10.0, 10.0, "mm"), "controller.offset_stroke5_mm": Limit(-10.0, 10.0, "mm"),
    "controller.mean_delta4_mm": _MM5, "controller.mean_delta5_mm": _MM5,
    "controller.compliance_mm_per_kg": Limit(0.0, 2e-3, "mm/kg", "5 mm at the rated load"),
    "load.payload_kg": _PAYLOAD,
    "experiment.step_deg": Limit(0.0, 5.0, "deg", "and max_deg/step_deg <= 100", lo_open=True),
    "experiment.max_deg": Limit(0.0, 5.0, "deg", "working range", lo_open=True),
    "experiment.runs": Limit(3, 200, "", "uniform design U_runs(runs^2): two factors need a generator besides 1"),
    "experiment.payloads_kg": _PAYLOAD,
    "experiment.payloads_kg count": Limit(1, 10, "entries"),
    "experiment.controllers count": Limit(1, 5, "entries", "each at most once"),
    "experiment.layers count": Limit(1, 2, "entries", "each at most once"),
    "experiment.points count": Limit(1, 10000, "points"),
    "experiment.points time": Limit(0.0, 3600.0, "s", "strictly increasing, at least step_s apart; "
                                    f"end/step_s <= {MAX_TRAJECTORY_STEPS:g} steps"),
    "experiment.points angle": Limit(-5.0, 5.0, "deg", "working range"),
    "faults count": Limit(0, 100, "entries"),
    "faults.time_s": Limit(0.0, 3600.0, "s"),
    "faults.value sensor_drift": Limit(-100.0, 100.0, "mm/s"),
    "faults.value supply_loss": Limit(0.0, 1.0, "", "fraction of the supply pressure left"),
    "faults.value leakage": Limit(0.0, 1e-9, "m³/(s·Pa)", "negative leakage would create oil"),
    "faults.value end_stop": Limit(-200.0, 200.0, "mm"),
    "scenario file size": Limit(0, MAX_FILE_BYTES, "bytes"),
    "string values": Limit(0, MAX_STRING_CHARS, "characters"),
    "analyze --stroke-step": Limit(0.05, 5.0, "mm", "grid <= ~1000 strokes per layer"),
    "analyze --bound": Limit(0.0, 100.0, "%", "", lo_open=True),
    "analyze --mc-tables": Limit(1, 100000, "tables"),
    "analyze --seed": _SEED,
    "design --runs": Limit(2, 1000, "runs", "the generator search grows with runs²"),
    "design --factors": Limit(1, 10, "factors", "and the generator search (candidates × runs² × factors) "
                              f"<= {MAX_DESIGN_WORK:g} (at most ~10 s)"),
    "identify --L4": _L, "identify --L5": _L,
    "sweep --samples": Limit(1, 10000, "tables per class"),
    "sweep --workers": Limit(1, 256, "processes"),
    "validate: measured poses file": Limit(0, 16 << 20, "bytes", "checked before the file is read"),
    "validate: measured poses rows": Limit(1, 200_000, "rows", "counted while reading; a column at most once"),
    "validate: controllers": Limit(1, 10, "names", "distinct controller names, each at most 64 characters"),
    "validate: payloads": Limit(1, 20, "values", "distinct payload_kg values, each within load.payload_kg's bound"),
    "validate --bootstrap": Limit(0, 200_000, "replicates", "resampled in blocks of at most 2^20 indices: "
                                  "memory does not grow with the file"),
    "shadow: record file": Limit(0, 256 << 20, "bytes", "CSV or MCAP, checked before the file is read"),
    "shadow: record samples": Limit(2, 2_000_000, "samples", "CSV rows (a column at most once) or /record "
                                    "messages (protobuf hltst.TableRecord; counted from the statistics first)"),
    "commands: targets file": Limit(0, 16 << 20, "bytes", "checked before the file is read"),
    "commands: targets rows": Limit(1, 100_000, "rows", "counted while reading; a column at most once"),
    "identify / shadow: MCAP file": Limit(0, 1 << 30, "bytes", "a run's log or a record; checked before reading"),
    "identify / shadow: MCAP messages": Limit(0, 4_000_000, "messages", "from the file's statistics, before "
                                              "reading (a campaign log holds ~574 000)"),
    "shadow --opcua: nodes": Limit(7, 8, "entries", "NODES.toml [nodes]: the record's columns, time_s optional"),
    "shadow --opcua: node id": Limit(1, 512, "characters", "ns=<index>;s=…, nsu=<URI>;s=…, ns=<index>;i=…"),
    "shadow --opcua: rate_hz": Limit(10.0, 1000.0, "Hz", "[sampling] rate_hz, else the stream's first interval"),
    "shadow --opcua --idle-s": Limit(0.0, 86400.0, "s", "no new sample for this long ends the follow and the "
                                     "reconnection attempts", lo_open=True),
    "shadow --opcua --reconnect-max-s": Limit(0.1, 60.0, "s", "reconnection backoff: 0.1 s, doubled per failed "
                                              "attempt up to this"),
    "opcua: port": Limit(1, 65535, "", "of an opc.tcp:// address"),
    "opcua --opcua-trust: files": Limit(1, 256, "files", "certificates of the trust folder (each file PEM or DER)"),
    "opcua --opcua-trust: file": Limit(1, 1 << 20, "bytes", "one file of the trust folder, checked before it is read"),
    "rehearse --rate": Limit(10.0, 1000.0, "Hz", "samples published per second, each a whole number of the "
                             "master's 1 ms steps"),
    "rehearse --duration-s": Limit(0.0, 86400.0, "s", "0: until Ctrl-C or SIGTERM"),
    "rehearse wear.time_s": Limit(0.0, 86400.0, "s", "the contour errors change at this time"),
}


def limits_markdown() -> str:
    """The README "Limits" table (generated from ``LIMITS`` and the identification row bounds)."""
    from .data import row_limits_text

    rows = ["| value | allowed | note |", "|---|---|---|"]
    rows += [f"| `{k}` | {v.text()} | {v.why} |" for k, v in LIMITS.items()]
    rows += [f"| `identify: {k}` | {text} | {why} |" for k, text, why in row_limits_text()]
    return "\n".join(rows)


@dataclass(frozen=True)
class Field:
    """One key: its type(s), default and an optional check returning an error message or None."""

    types: tuple
    default: object = None
    check: object = None
    doc: str = ""
    items: tuple | None = None      # element types of a list


def _positive(v):
    return None if v > 0 else "must be > 0"


def _non_negative(v):
    return None if v >= 0 else "must be >= 0"


def _angle(v):
    lim = _TABLE.get().angle_limit_deg
    return None if abs(v) <= lim + 1e-9 else f"{show(v)} deg is beyond the ±{lim:g} deg working range"


def table_limit(name: str) -> Limit | None:
    """The bound of a scenario key that follows the table (angles: its working range; payloads: twice its rated
    payload), or None; for the default table these are the ``LIMITS`` entries."""
    t = _TABLE.get()
    if name == "experiment.max_deg":
        return Limit(0.0, t.angle_limit_deg, "deg", "working range", lo_open=True)
    if name in ("load.payload_kg", "experiment.payloads_kg"):
        return Limit(0.0, 2.0 * t.rated_payload_kg, "kg", "2x the rated payload")
    return None


def _controller(v):
    return None if v in CONTROLLERS else f"unknown controller {show(v)}; one of {', '.join(CONTROLLERS)}"


def _unique(v):
    seen = set()
    for x in v:
        if x in seen:
            return f"{x!r} is given twice"
        seen.add(x)
    return None


def _controllers(v):
    for c in v:
        if (msg := _controller(c)):
            return msg
    return _unique(v)


def _layers(v):
    if any(x not in ("pitch", "roll") for x in v):
        return "must be a non-empty list of 'pitch' and/or 'roll'"
    return _unique(v)


def _points(v):
    """Shape, finiteness, bounds and order of trajectory points [[time_s, pitch_deg, roll_deg], …]."""
    t_lim = LIMITS["experiment.points time"]
    last = None
    for i, p in enumerate(v):
        if not (isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             for x in p)):
            return f"point {i + 1} must be [time_s, pitch_deg, roll_deg] (three numbers), got {show(p)}"
        if (msg := t_lim.problem(p[0])):
            return f"point {i + 1}: time {msg}"
        if last is not None and not p[0] > last:
            return f"point {i + 1}: times must increase ({show(p[0])} s after {show(last)} s)"
        last = p[0]
        for a in p[1:]:
            if isinstance(a, float) and not math.isfinite(a):
                return f"point {i + 1}: angle must be finite, got {a!r}"
            if (msg := _angle(a)):
                return f"point {i + 1}: {msg}"
    return None


NUM = (int, float)
_plant_defaults = PlantParams()
_PLANT = {name: Field((int,) if isinstance(getattr(_plant_defaults, name), int) else NUM,
                      getattr(_plant_defaults, name), _positive if name in ("L4_mm", "L5_mm",
                      "contact_stiffness_N_per_mm", "pulleys_per_side") else
                      (_non_negative if name in ("incl_noise_deg", "incl_quantum_deg") else None))
          for name in _plant_defaults.__dataclass_fields__}

SCHEMA = {
    "": {
        "name": Field((str,), None, lambda v: None if re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}", v) else
                      "must be 1-64 characters of letters, digits, '_', '-', '.', not starting with '.' or '-'",
                      "scenario name (run ids start with it)"),
        "kind": Field((str,), None, lambda v: None if v in KINDS else f"unknown kind {show(v)}; one of {', '.join(KINDS)}"),
        "description": Field((str,), ""),
        "table": Field((str,), None, None, "table description file, relative to the scenario file"),
    },
    "run": {
        "step_s": Field(NUM, 0.001, lambda v: None if 1e-5 <= v <= 0.01 else "must be within [1e-5, 0.01] s"),
        "seed": Field((int,), 0),
        "max_move_s": Field(NUM, 3.0, _positive, "give up a move that has not settled after this long"),
        "settle_velocity_mm_s": Field(NUM, 0.05, _positive, "all cylinders slower than this ..."),
        "settle_dwell_s": Field(NUM, 0.2, _positive, "... for this long = settled"),
        "read_window_s": Field(NUM, 0.1, _positive, "measured angles are averaged over the last part of the dwell"),
        "hold_s": Field(NUM, 0.0, _non_negative, "extra time at the end of a trajectory"),
        "pair_divergence_mm": Field(NUM, 1.0, _positive, "a layer whose two cylinders differ more is stopped"),
    },
    "plant": _PLANT,
    "controller": {
        "mode": Field((str,), "linear", _controller),
        "delta_r4_mm": Field(NUM, 0.0),
        "delta_r5_mm": Field(NUM, 0.0),
        "offset_stroke4_mm": Field(NUM, 0.0),
        "offset_stroke5_mm": Field(NUM, 0.0),
        "mean_delta4_mm": Field(NUM, 0.0),
        "mean_delta5_mm": Field(NUM, 0.0),
        "compliance_mm_per_kg": Field(NUM, 0.0, _non_negative),
    },
    "load": {"payload_kg": Field(NUM, 0.0, _non_negative)},
    "experiment": {
        "layers": Field((list,), ["pitch", "roll"], _layers, items=(str,)),
        "step_deg": Field(NUM, 1.0, _positive),
        "max_deg": Field(NUM, 5.0, lambda v: _positive(v) or _angle(v)),
        "runs": Field((int,), 13, lambda v: None if 2 <= v <= 200 else "must be within [2, 200]"),
        "payloads_kg": Field((list,), [0.0, 2500.0], None, items=NUM),
        "controllers": Field((list,), ["linear", "compensated"], _controllers, items=(str,)),
        "points": Field((list,), [], _points, items=(list,)),
    },
}

FAULT_FIELDS = {
    "time_s": Field(NUM, None, _non_negative, "run time at which the fault starts"),
    "instance": Field((str,), None, None, "FMU instance"),
    "kind": Field((str,), None, None, "fault kind (twin.runner.inputs.faults.KINDS)"),
    "value": Field(NUM, None, None, "magnitude, kind-specific (optional)"),
}

#: Which experiment keys each kind uses (others are an error: they would be silently ignored).
EXPERIMENT_KEYS = {
    "identification": {"layers", "step_deg", "max_deg"},
    "uniform_design": {"runs", "payloads_kg", "controllers"},
    "trajectory": {"points"},
    "campaign": {"layers", "step_deg", "max_deg", "runs", "payloads_kg", "controllers"},
}


@dataclass
class Scenario:
    """A validated scenario: every section filled with defaults; ``source`` is the file it came from."""

    name: str
    kind: str
    description: str
    run: dict
    plant: dict
    controller: dict
    load: dict
    experiment: dict
    faults: list = field(default_factory=list)
    source: str = "<defaults>"
    text: str = ""
    overrides: list = field(default_factory=list)
    table: TableSpec = PAPER_TABLE

    def plant_params(self) -> PlantParams:
        return PlantParams(**self.plant)

    def as_dict(self) -> dict:
        d = {"name": self.name, "kind": self.kind, "description": self.description,
             "run": self.run, "plant": self.plant, "controller": self.controller, "load": self.load,
             "experiment": self.experiment, "overrides": self.overrides, "table": self.table.as_dict()}
        if self.faults:
            d["faults"] = self.faults
        return d


def _type_ok(value, types) -> bool:
    if isinstance(value, bool):
        return bool in types
    if int in types and float in types:
        return isinstance(value, (int, float))
    return isinstance(value, types)


def _type_name(types) -> str:
    if types == NUM:
        return "a number"
    return {str: "a string", int: "an integer", list: "a list", bool: "true/false"}.get(types[0], str(types))


def check_value(source, text, section, key, value, spec: Field, line=None, name=None):
    """Type, finiteness, ``LIMITS`` bound (of the value, or of each entry and the count of a list) and the
    field's own check; returns the value (numbers of NUM fields as float)."""
    full = name or (f"{section}.{key}" if section else key)
    line = line if line is not None else line_of(text, section, key)

    def fail(msg):
        raise ScenarioError(source, full, line or None, msg)

    if not _type_ok(value, spec.types):
        fail(f"must be {_type_name(spec.types)}, got {show(value)}")
    if isinstance(value, float) and not math.isfinite(value):
        fail(f"must be finite, got {value!r}")
    if isinstance(value, str) and len(value) > MAX_STRING_CHARS:
        fail(f"at most {MAX_STRING_CHARS} characters, got {len(value)}")
    limit = table_limit(f"{section}.{key}") or LIMITS.get(f"{section}.{key}")
    if isinstance(value, list):
        count = LIMITS.get(f"{section}.{key} count")
        if count is not None and (msg := count.problem(len(value))):
            fail(f"number of entries {msg}")
        if not value and spec.items is not None:
            fail("needs at least one entry")
        if spec.items is not None:
            for i, x in enumerate(value):
                if not _type_ok(x, spec.items):
                    fail(f"entry {i + 1} must be {_type_name(spec.items)}, got {show(x)}")
                if isinstance(x, float) and not math.isfinite(x):
                    fail(f"entry {i + 1} must be finite, got {x!r}")
                if spec.items == NUM and limit is not None and (msg := limit.problem(x)):
                    fail(f"entry {i + 1} {msg}")
    elif limit is not None and isinstance(value, (int, float)) and (msg := limit.problem(value)):
        fail(msg)
    if spec.check is not None and (msg := spec.check(value)):
        fail(msg)
    if spec.types == NUM:
        try:
            return float(value)
        except OverflowError:
            fail(f"too large for a float, got {show(value)}")
    return value


def parse_scenario(text: str, source: str = "<string>", overrides: list[str] | None = None,
                   table: TableSpec | None = None) -> Scenario:
    """Parse and validate scenario TOML text; apply ``--set section.key=value`` overrides. The table is ``table``
    (``--table``) if given, else the file's top-level ``table = "FILE"`` (relative to the scenario file), else the
    default table; its working range and rated payload bound the scenario's angles and payloads, and its machine
    parts are the plant's defaults."""
    data = parse_toml(text, source, "a scenario")
    faults = data.pop("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise ScenarioError(source, "faults", _fault_line(text, 0, None), "must be [[faults]] tables")
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in SCHEMA or key == "":
                raise ScenarioError(source, key, line_of(text, key, None),
                                    f"unknown section [{key}]; known: {', '.join(s for s in SCHEMA if s)}")
        elif key in SCHEMA:
            raise ScenarioError(source, key, line_of(text, "", key) or line_of(text, key, None),
                                f"must be a [{key}] table, got {show(value)}")
        elif key not in SCHEMA[""]:
            raise ScenarioError(source, key, line_of(text, "", key),
                                f"unknown key; known top-level keys: {', '.join(SCHEMA[''])}")
    for key in ("name", "kind"):
        if key not in data:
            raise ScenarioError(source, key, None, "missing value (required)")
    if table is None:
        table = _scenario_table(source, text, data.get("table"))
    token = _TABLE.set(table)
    try:
        return _parse_checked(data, faults, text, source, overrides, table)
    finally:
        _TABLE.reset(token)


def _scenario_table(source: str, text: str, name) -> TableSpec:
    """The table a scenario names (``table = "FILE"``, relative to the scenario file), or the default table."""
    from .table_file import default_table, load_table

    if name is None:
        return default_table()
    where = (source, "table", line_of(text, "", "table"))
    if not isinstance(name, str) or not name or len(name) > MAX_STRING_CHARS:
        raise ScenarioError(*where, f"must be the path of a table file, got {show(name)}")
    path = Path(name)
    if not path.is_absolute() and not source.startswith("<"):
        path = Path(source).resolve().parent / path
    try:
        if not path.is_file():
            raise ScenarioError(*where, f"{name}: no such table file ({path})")
    except OSError as exc:
        raise ScenarioError(*where, f"{show(name)}: cannot read: {exc.strerror or exc}") from None
    return load_table(path)


def _parse_checked(data, faults, text, source, overrides, table) -> Scenario:
    out = {"": {}}
    for section, fields_ in SCHEMA.items():
        given = data if section == "" else data.get(section, {})
        if section:
            out[section] = {}
        for key, value in given.items():
            if section == "" and isinstance(value, dict):
                continue
            if key not in fields_:
                raise ScenarioError(source, f"{section}.{key}" if section else key, line_of(text, section, key),
                                    f"unknown key in [{section}]; known: {', '.join(fields_)}")
            if section == "experiment" and key not in EXPERIMENT_KEYS[(kind := out[""]["kind"])]:
                raise ScenarioError(source, f"experiment.{key}", line_of(text, "experiment", key),
                                    f"not used by kind {kind!r} (it uses: {', '.join(sorted(EXPERIMENT_KEYS[kind]))})")
            out[section][key] = check_value(source, text, section, key, value, fields_[key])
    kind = out[""]["kind"]
    applied = []
    overridden = set()
    for item in overrides or []:
        section, key, value = _parse_override(item)
        fields_ = SCHEMA.get(section)
        if fields_ is None or section == "":
            raise ScenarioError("--set", item, None, f"unknown section {section!r}; known: "
                                f"{', '.join(s for s in SCHEMA if s)}")
        if key not in fields_:
            raise ScenarioError("--set", f"{section}.{key}", None, f"unknown key in [{section}]; known: {', '.join(fields_)}")
        if section == "experiment" and key not in EXPERIMENT_KEYS[kind]:
            raise ScenarioError("--set", f"{section}.{key}", None, f"not used by kind {kind!r}")
        out[section][key] = check_value("--set", "", section, key, value, fields_[key], line=0)
        applied.append(f"{section}.{key}={value!r}")
        overridden.add(f"{section}.{key}")
    # defaults (the plant's machine parts and the campaign's rated payload from the table)
    table_defaults = {"plant": table.plant_defaults(),
                      "experiment": {"payloads_kg": [0.0, float(table.rated_payload_kg)],
                                     "max_deg": float(table.angle_limit_deg)}}
    for section, fields_ in SCHEMA.items():
        for key, spec in fields_.items():
            if section == "experiment" and key not in EXPERIMENT_KEYS[kind]:
                continue
            if key not in out[section]:
                default = table_defaults.get(section, {}).get(key, spec.default)
                out[section][key] = copy.deepcopy(default)
    checked_faults = []
    for k, entry in enumerate(faults):
        item = {}
        for key, value in entry.items():
            if key not in FAULT_FIELDS:
                raise ScenarioError(source, f"faults[{k}].{key}", _fault_line(text, k, key),
                                    f"unknown key; known: {', '.join(FAULT_FIELDS)}")
            item[key] = check_value(source, text, "faults", key, value, FAULT_FIELDS[key],
                                     line=_fault_line(text, k, key), name=f"faults[{k}].{key}")
        for key in ("time_s", "instance", "kind"):
            if key not in item:
                raise ScenarioError(source, f"faults[{k}].{key}", _fault_line(text, k, None), "missing value (required)")
        from .faults import KINDS, check_fault

        if (msg := check_fault(item)):
            raise ScenarioError(source, f"faults[{k}].kind", _fault_line(text, k, "kind"), msg)
        if "value" in item:
            where = (source, f"faults[{k}].value", _fault_line(text, k, "value"))
            if KINDS[item["kind"]][2] is not None:
                raise ScenarioError(*where, f"fault {item['kind']} takes no value")
            if (msg := LIMITS[f"faults.value {item['kind']}"].problem(item["value"])):
                raise ScenarioError(*where, msg)
        checked_faults.append(item)
    if len(checked_faults) > LIMITS["faults count"].hi:
        raise ScenarioError(source, "faults", _fault_line(text, 100, None), "at most 100 faults")
    _check_together(out, kind, source, text, overridden)
    if kind == "trajectory" and out["experiment"]["points"]:
        p = out["experiment"]["points"]
        end = p[-1][0] + max(out["run"]["hold_s"], 0.5)
        for k, f in enumerate(checked_faults):
            if f["time_s"] >= end:
                raise ScenarioError(source, f"faults[{k}].time_s", _fault_line(text, k, "time_s"),
                                    f"{f['time_s']:g} s is not before the trajectory's end ({end:g} s): the fault "
                                    "would never start")
    try:
        PlantParams(**out["plant"])
    except ValueError as exc:
        raise ScenarioError(source, "plant", line_of(text, "plant", None), str(exc)) from None
    return Scenario(out[""]["name"], kind, out[""].get("description", ""), out["run"], out["plant"],
                    out["controller"], out["load"], out["experiment"], checked_faults, source, text, applied, table)


def _check_together(out: dict, kind: str, source: str, text: str, overridden: set) -> None:
    """Bounds that involve several values (each one alone is within its LIMITS entry)."""

    def fail(section, key, msg):
        if f"{section}.{key}" in overridden:
            raise ScenarioError("--set", f"{section}.{key}", None, msg)
        raise ScenarioError(source, f"{section}.{key}", line_of(text, section, key), msg)

    run, e, plant = out["run"], out["experiment"], out["plant"]
    steps = run["max_move_s"] / run["step_s"]
    if steps > MAX_MOVE_STEPS:
        fail("run", "max_move_s", f"{run['max_move_s']:g} s at step_s {run['step_s']:g} s is {steps:.3g} steps; "
             f"at most {MAX_MOVE_STEPS} per move")
    if run["settle_dwell_s"] < run["step_s"]:
        fail("run", "settle_dwell_s", f"{run['settle_dwell_s']:g} s is shorter than one step (run.step_s = "
             f"{run['step_s']:g} s)")
    if run["settle_dwell_s"] >= run["max_move_s"]:
        fail("run", "settle_dwell_s", f"{run['settle_dwell_s']:g} s must be shorter than run.max_move_s "
             f"({run['max_move_s']:g} s), or no move could settle")
    if "step_deg" in e and "max_deg" in e and e["max_deg"] / e["step_deg"] > 100:
        fail("experiment", "step_deg", f"{e['step_deg']} deg gives more than 100 steps up to {e['max_deg']} deg")
    if "step_deg" in e and "max_deg" in e and e["step_deg"] > e["max_deg"] + 1e-9:
        fail("experiment", "step_deg", f"{e['step_deg']:g} deg is larger than experiment.max_deg ({e['max_deg']:g} deg): "
             "the protocol would hold every layer at 0 deg only")
    if kind == "campaign" and "load_aware" in e["controllers"] and max(e["payloads_kg"]) <= 0:
        fail("experiment", "controllers", "the load_aware controller needs a payload > 0 in experiment.payloads_kg "
             "(its compliance is identified at the largest payload)")
    if kind == "campaign" and sorted(e["layers"]) != ["pitch", "roll"]:
        fail("experiment", "layers", "a campaign identifies both layers (its model fits Δr4 and Δr5 from both)")
    payloads = [out["load"]["payload_kg"], *e.get("payloads_kg", [])]
    deflection = max(payloads) * G_M_PER_S2 / (2.0 * plant["pulleys_per_side"]) / plant["contact_stiffness_N_per_mm"]
    if deflection > MAX_DEFLECTION_MM:
        fail("plant", "contact_stiffness_N_per_mm",
             f"{plant['contact_stiffness_N_per_mm']:g} N/mm deflects {deflection:.3g} mm under {max(payloads):g} kg "
             f"on {plant['pulleys_per_side']} pulley(s) per side; at most {MAX_DEFLECTION_MM:g} mm")
    if kind == "trajectory":
        points = e["points"]
        if not points:
            fail("experiment", "points", "a trajectory needs at least one point")
        gaps = [b[0] - a[0] for a, b in zip(points, points[1:])]
        if gaps and min(gaps) < run["step_s"] - 1e-12:
            i = gaps.index(min(gaps))
            fail("experiment", "points", f"point {i + 2}: {gaps[i]:g} s after point {i + 1}, less than one step "
                 f"(run.step_s = {run['step_s']:g} s): nothing would be simulated for it")
        end = points[-1][0] + max(run["hold_s"], 0.5)
        t_max = LIMITS["experiment.points time"].hi
        if end > t_max:
            section, key = ("run", "hold_s") if run["hold_s"] > 0.5 else ("experiment", "points")
            fail(section, key, f"the trajectory ends at {end:g} s (last point + max(hold_s, 0.5 s)); at most {t_max:g} s")
        if end / run["step_s"] > MAX_TRAJECTORY_STEPS:
            fail("run", "step_s", f"the trajectory is {end / run['step_s']:.3g} steps of {run['step_s']:g} s; "
                 f"at most {MAX_TRAJECTORY_STEPS:g}")


def _fault_line(text: str, index: int, key: str | None) -> int | None:
    """Line of ``key`` in the index-th [[faults]] table (or of its header)."""
    return array_table_line(text, "faults", index, key)


def _parse_override(item: str):
    if "=" not in item:
        raise ScenarioError("--set", item, None, "expected section.key=value")
    path, raw = item.split("=", 1)
    parts = path.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ScenarioError("--set", path, None, "expected section.key=value (e.g. plant.delta_pitch_side2_mm=-0.3)")
    if len(raw) > MAX_STRING_CHARS:
        raise ScenarioError("--set", path, None, f"value of {len(raw)} characters; at most {MAX_STRING_CHARS}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word such as compensated
    except RecursionError:
        raise ScenarioError("--set", path, None, "value nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ScenarioError("--set", path, None, f"not a value: {show(str(exc), 200)}") from None
    return parts[0], parts[1], value


def load_scenario(path, overrides: list[str] | None = None, table: TableSpec | None = None) -> Scenario:
    path = Path(path)
    return parse_scenario(read_input_text(path, "a scenario"), str(path), overrides, table)
