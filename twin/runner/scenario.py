"""Scenario files (TOML): schema, loading, ``--set`` overrides. Checked before any FMU is loaded.

Every problem raises ``ScenarioError`` naming the file, the key (``section.key``) and the line of the key in
the file (or ``--set`` for a command-line override). The schema is ``SCHEMA`` below; README "Scenarios"
documents it for users.
"""
from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..core.geometry import ANGLE_LIMIT_RAD, PlantParams

KINDS = ("identification", "uniform_design", "trajectory", "campaign")
CONTROLLERS = {"linear": 0, "nominal": 1, "compensated": 2, "extended": 3, "load_aware": 4}
ANGLE_LIMIT_DEG = math.degrees(ANGLE_LIMIT_RAD)


class ScenarioError(ValueError):
    """A scenario problem; str() is 'FILE:LINE: KEY: message'."""

    def __init__(self, source: str, key: str, line: int | None, message: str):
        self.source, self.key, self.line, self.message = source, key, line, message
        where = f"{source}:{line}" if line else source
        super().__init__(f"{where}: {key}: {message}" if key else f"{where}: {message}")


@dataclass(frozen=True)
class Field:
    """One key: its type(s), default and an optional check returning an error message or None."""

    types: tuple
    default: object = None
    check: object = None
    doc: str = ""


def _positive(v):
    return None if v > 0 else "must be > 0"


def _non_negative(v):
    return None if v >= 0 else "must be >= 0"


def _angle(v):
    return None if abs(v) <= ANGLE_LIMIT_DEG + 1e-9 else f"{v} deg is beyond the ±{ANGLE_LIMIT_DEG:g} deg working range"


def _controller(v):
    return None if v in CONTROLLERS else f"unknown controller {v!r}; one of {', '.join(CONTROLLERS)}"


def _controllers(v):
    if not v:
        return "needs at least one controller"
    for c in v:
        if (msg := _controller(c)):
            return msg
    return None


def _layers(v):
    if not v or any(x not in ("pitch", "roll") for x in v):
        return "must be a non-empty list of 'pitch' and/or 'roll'"
    return None


def _payloads(v):
    if not v or any(not isinstance(x, (int, float)) or isinstance(x, bool) or x < 0 for x in v):
        return "must be a non-empty list of masses >= 0 kg"
    return None


def _points(v):
    last = -1.0
    for i, p in enumerate(v):
        if not (isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             for x in p)):
            return f"point {i + 1} must be [time_s, pitch_deg, roll_deg]"
        if p[0] < last:
            return f"point {i + 1}: times must not decrease"
        last = p[0]
        for a in p[1:]:
            if (msg := _angle(a)):
                return f"point {i + 1}: {msg}"
    return None if v else "needs at least one point"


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
        "kind": Field((str,), None, lambda v: None if v in KINDS else f"unknown kind {v!r}; one of {', '.join(KINDS)}"),
        "description": Field((str,), ""),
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
        "layers": Field((list,), ["pitch", "roll"], _layers),
        "step_deg": Field(NUM, 1.0, _positive),
        "max_deg": Field(NUM, 5.0, lambda v: _positive(v) or _angle(v)),
        "runs": Field((int,), 13, lambda v: None if 2 <= v <= 200 else "must be within [2, 200]"),
        "payloads_kg": Field((list,), [0.0, 2500.0], _payloads),
        "controllers": Field((list,), ["linear", "compensated"], _controllers),
        "points": Field((list,), [], None),
    },
}

FAULT_FIELDS = {
    "time_s": Field(NUM, None, _non_negative, "run time at which the fault starts"),
    "instance": Field((str,), None, None, "FMU instance"),
    "kind": Field((str,), None, None, "fault kind (twin.runner.faults.KINDS)"),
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

    def plant_params(self) -> PlantParams:
        return PlantParams(**self.plant)

    def as_dict(self) -> dict:
        d = {"name": self.name, "kind": self.kind, "description": self.description,
             "run": self.run, "plant": self.plant, "controller": self.controller, "load": self.load,
             "experiment": self.experiment, "overrides": self.overrides}
        if self.faults:
            d["faults"] = self.faults
        return d


def _line_of(text: str, section: str, key: str | None) -> int | None:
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
    return header_line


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


def _check_value(source, text, section, key, value, spec: Field, line=None):
    full = f"{section}.{key}" if section else key
    line = line if line is not None else _line_of(text, section, key)
    if not _type_ok(value, spec.types):
        raise ScenarioError(source, full, line, f"must be {_type_name(spec.types)}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(source, full, line, f"must be finite, got {value!r}")
    if spec.check is not None and (msg := spec.check(value)):
        raise ScenarioError(source, full, line, msg)
    return float(value) if spec.types == NUM else value


def parse_scenario(text: str, source: str = "<string>", overrides: list[str] | None = None) -> Scenario:
    """Parse and validate scenario TOML text; apply ``--set section.key=value`` overrides."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ScenarioError(source, "", int(m.group(1)) if m else None, f"not valid TOML: {exc}") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise ScenarioError(source, "", None, f"not valid TOML: {exc}") from None
    faults = data.pop("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise ScenarioError(source, "faults", _fault_line(text, 0, None), "must be [[faults]] tables")
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in SCHEMA or key == "":
                raise ScenarioError(source, key, _line_of(text, key, None),
                                    f"unknown section [{key}]; known: {', '.join(s for s in SCHEMA if s)}")
        elif key not in SCHEMA[""]:
            raise ScenarioError(source, key, _line_of(text, "", key),
                                f"unknown key; known top-level keys: {', '.join(SCHEMA[''])}")
    for key in ("name", "kind"):
        if key not in data:
            raise ScenarioError(source, key, None, "missing value (required)")
    out = {"": {}}
    for section, fields_ in SCHEMA.items():
        given = data if section == "" else data.get(section, {})
        if section:
            out[section] = {}
        for key, value in given.items():
            if section == "" and isinstance(value, dict):
                continue
            if key not in fields_:
                raise ScenarioError(source, f"{section}.{key}" if section else key, _line_of(text, section, key),
                                    f"unknown key in [{section}]; known: {', '.join(fields_)}")
            out[section][key] = _check_value(source, text, section, key, value, fields_[key])
    kind = out[""]["kind"]
    for key in out["experiment"]:
        if key not in EXPERIMENT_KEYS[kind]:
            raise ScenarioError(source, f"experiment.{key}", _line_of(text, "experiment", key),
                                f"not used by kind {kind!r} (it uses: {', '.join(sorted(EXPERIMENT_KEYS[kind]))})")
    applied = []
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
        out[section][key] = _check_value("--set", "", section, key, value, fields_[key], line=0)
        applied.append(f"{section}.{key}={value!r}")
    # defaults
    for section, fields_ in SCHEMA.items():
        for key, spec in fields_.items():
            if section == "experiment" and key not in EXPERIMENT_KEYS[kind]:
                continue
            if key not in out[section]:
                out[section][key] = copy.deepcopy(spec.default)
    checked_faults = []
    for k, entry in enumerate(faults):
        item = {}
        for key, value in entry.items():
            if key not in FAULT_FIELDS:
                raise ScenarioError(source, f"faults[{k}].{key}", _fault_line(text, k, key),
                                    f"unknown key; known: {', '.join(FAULT_FIELDS)}")
            item[key] = _check_value(source, text, "faults", key, value, FAULT_FIELDS[key],
                                     line=_fault_line(text, k, key))
        for key in ("time_s", "instance", "kind"):
            if key not in item:
                raise ScenarioError(source, f"faults[{k}].{key}", _fault_line(text, k, None), "missing value (required)")
        from .faults import check_fault

        if (msg := check_fault(item)):
            raise ScenarioError(source, f"faults[{k}].kind", _fault_line(text, k, "kind"), msg)
        checked_faults.append(item)
    e = out["experiment"]
    if "step_deg" in e and "max_deg" in e and e["max_deg"] / e["step_deg"] > 100:
        raise ScenarioError(source, "experiment.step_deg", _line_of(text, "experiment", "step_deg"),
                            f"{e['step_deg']} deg gives more than 100 steps up to {e['max_deg']} deg")
    if len(e.get("points", [])) > 10000:
        raise ScenarioError(source, "experiment.points", _line_of(text, "experiment", "points"),
                            "at most 10000 points")
    if len(checked_faults) > 100:
        raise ScenarioError(source, "faults", _fault_line(text, 100, None), "at most 100 faults")
    if kind == "trajectory" and (msg := _points(out["experiment"]["points"])):
        raise ScenarioError(source, "experiment.points", _line_of(text, "experiment", "points"), msg)
    try:
        PlantParams(**out["plant"])
    except ValueError as exc:
        raise ScenarioError(source, "plant", _line_of(text, "plant", None), str(exc)) from None
    return Scenario(out[""]["name"], kind, out[""].get("description", ""), out["run"], out["plant"],
                    out["controller"], out["load"], out["experiment"], checked_faults, source, text, applied)


def _fault_line(text: str, index: int, key: str | None) -> int | None:
    """Line of ``key`` in the index-th [[faults]] table (or of its header)."""
    lines = text.splitlines()
    seen = -1
    in_it = False
    header = None
    for i, raw in enumerate(lines, start=1):
        s = raw.strip()
        if s.startswith("[[") and s.rstrip("]").strip("[ ").strip() == "faults":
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


def _parse_override(item: str):
    if "=" not in item:
        raise ScenarioError("--set", item, None, "expected section.key=value")
    path, raw = item.split("=", 1)
    parts = path.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ScenarioError("--set", path, None, "expected section.key=value (e.g. plant.delta_pitch_side2_mm=-0.3)")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word such as compensated
    return parts[0], parts[1], value


def load_scenario(path, overrides: list[str] | None = None) -> Scenario:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(str(path), "", None, f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(str(path), "", None, f"not UTF-8 text: {exc}") from None
    return parse_scenario(text, str(path), overrides)
