"""Table description files (TOML): one swing table of this family, validated before any work.

A file names the table, its rated payload and working range, both layers' Table 1 quantities and, optionally,
the machine's parts (``[cylinders]``, ``[pulleys]``, ``[inclinometer]``); docs/tables.md documents the keys.
Every problem raises ``ScenarioError`` ('FILE:LINE: key: message'), like a scenario. The result is a
``twin.core.geometry.TableSpec``; the core knows nothing of files.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

from ...core.geometry import CYLINDER_KEYS, LAYER_KEYS, PAPER_TABLE, LayerGeometry, TableSpec
from ...core.hydraulics import CylinderParams
from ...core.plant import cylinder_capacity_N, rated_cylinder_load_N, sized_cylinder
from .toml_text import Limit, ScenarioError, line_of, parse_toml, read_input_text, show

#: The shipped tables (package data): ``paper.toml`` is the default of every command.
TABLES_DIR = Path(__file__).resolve().parents[2] / "tables"
DEFAULT_TABLE_FILE = TABLES_DIR / "paper.toml"

#: Bounds of every number of a table file.
LENGTH = Limit(0.0, 10000.0, "mm", "a length of the mechanism", lo_open=True)
TOP = {
    "name": None,
    "rated_payload_kg": Limit(0.0, 1.0e6, "kg", "", lo_open=True),
    "angle_limit_deg": Limit(0.0, 30.0, "deg", "working range ±angle_limit_deg of both angles", lo_open=True),
}
REQUIRED_LAYER_KEYS = ("r_mm", "m_mm", "s_m_mm", "s_min_mm", "s_max_mm", "l_mm", "L_mm")
CYLINDER_LIMITS = {k: Limit(0.0, 1.0e12, "", "see twin.core.hydraulics.CylinderParams") for k in CYLINDER_KEYS}
PULLEY_LIMITS = {"per_side": Limit(1, 16, "", "pulleys sharing one side's load (an FMU Integer)"),
                 "contact_stiffness_N_per_mm": Limit(1e3, 1e9, "N/mm", "radial stiffness of one pulley support")}
INCLINOMETER_LIMITS = {"noise_deg": Limit(0.0, 0.5, "deg"), "quantum_deg": Limit(0.0, 0.1, "deg")}
SECTIONS = {"pitch": None, "roll": None, "cylinders": CYLINDER_LIMITS, "pulleys": PULLEY_LIMITS,
            "inclinometer": INCLINOMETER_LIMITS}
#: Safety factor of the sizing rule: a cylinder holds the largest rated gravity load of the working range
#: this many times over at the working pressure (docs/tables.md "Sizing").
SIZING_MARGIN = 2.0


def _number(source, text, section, key, value, limit: Limit, integer: bool = False):
    where = (source, f"{section}.{key}" if section else key, line_of(text, section, key))
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ScenarioError(*where, f"must be {'an integer' if integer else 'a number'}, got {show(value)}")
    if (msg := limit.problem(value)):
        raise ScenarioError(*where, msg)
    return int(value) if integer else float(value)


def parse_table(text: str, source: str = "<string>") -> TableSpec:
    """Parse and validate table TOML text."""
    data = parse_toml(text, source, "a table file")
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in SECTIONS:
                raise ScenarioError(source, key, line_of(text, key, None),
                                    f"unknown section [{key}]; known: {', '.join(SECTIONS)}")
        elif key in SECTIONS:
            raise ScenarioError(source, key, line_of(text, "", key), f"must be a [{key}] table, got {show(value)}")
        elif key not in TOP:
            raise ScenarioError(source, key, line_of(text, "", key),
                                f"unknown key; known top-level keys: {', '.join(TOP)}")
    for key in (*TOP, "pitch", "roll"):
        if key not in data:
            raise ScenarioError(source, key, None, "missing value (required)" if key in TOP else
                                f"missing section [{key}] (required)")
    name = data["name"]
    if not (isinstance(name, str) and 1 <= len(name) <= 64 and name.isprintable()):
        raise ScenarioError(source, "name", line_of(text, "", "name"), f"must be a name of 1-64 printable "
                            f"characters, got {show(name)}")
    rated = _number(source, text, "", "rated_payload_kg", data["rated_payload_kg"], TOP["rated_payload_kg"])
    limit_deg = _number(source, text, "", "angle_limit_deg", data["angle_limit_deg"], TOP["angle_limit_deg"])
    layers = {}
    for layer in ("pitch", "roll"):
        sec = data[layer]
        for key in sec:
            if key not in LAYER_KEYS:
                raise ScenarioError(source, f"{layer}.{key}", line_of(text, layer, key),
                                    f"unknown key in [{layer}]; known: {', '.join(LAYER_KEYS)}")
        for key in REQUIRED_LAYER_KEYS:
            if key not in sec:
                raise ScenarioError(source, f"{layer}.{key}", line_of(text, layer, None), "missing value (required)")
        kw = {key: _number(source, text, layer, key, sec[key], LENGTH) for key in sec}
        layers[layer] = _layer(source, text, layer, kw, math.radians(limit_deg))
    machine = {}
    for section, limits in (("cylinders", CYLINDER_LIMITS), ("pulleys", PULLEY_LIMITS),
                            ("inclinometer", INCLINOMETER_LIMITS)):
        sec = data.get(section, {})
        for key, value in sec.items():
            if key not in limits:
                raise ScenarioError(source, f"{section}.{key}", line_of(text, section, key),
                                    f"unknown key in [{section}]; known: {', '.join(limits)}")
            machine[(section, key)] = _number(source, text, section, key, value, limits[key],
                                              integer=(section, key) == ("pulleys", "per_side"))
    cyl_given = {k: v for (s, k), v in machine.items() if s == "cylinders"}
    try:
        base = replace(CylinderParams(), **cyl_given)
    except ValueError as exc:
        key = next((k for k in cyl_given if k in str(exc)), None)
        raise ScenarioError(source, f"cylinders.{key}" if key else "cylinders",
                            line_of(text, "cylinders", key), str(exc)) from None
    pitch, roll = layers["pitch"], layers["roll"]
    limit_rad = math.radians(limit_deg)
    if "bore_mm" in cyl_given:
        cylinder = base
        load = rated_cylinder_load_N(pitch, roll, rated, limit_rad)
        capacity = cylinder_capacity_N(cylinder)
        if capacity < load:
            raise ScenarioError(source, "cylinders.bore_mm", line_of(text, "cylinders", "bore_mm"),
                                f"a {cylinder.bore_mm:g} mm bore at {cylinder.supply_pressure_Pa / 1e6:g} MPa holds "
                                f"{capacity:.0f} N; the rated payload loads a cylinder with {load:.0f} N")
    else:
        cylinder = sized_cylinder(base, pitch, roll, rated, limit_rad, SIZING_MARGIN)
    get = machine.get
    try:
        return TableSpec(name, rated, limit_rad, pitch, roll, cylinder,
                         get(("pulleys", "contact_stiffness_N_per_mm"), PAPER_TABLE.contact_stiffness_N_per_mm),
                         get(("pulleys", "per_side"), PAPER_TABLE.pulleys_per_side),
                         get(("inclinometer", "noise_deg"), PAPER_TABLE.incl_noise_deg),
                         get(("inclinometer", "quantum_deg"), PAPER_TABLE.incl_quantum_deg))
    except ValueError as exc:
        raise ScenarioError(source, "", None, str(exc)) from None


def _layer(source, text, layer, kw, limit_rad) -> LayerGeometry:
    """One layer, with each relation checked against the file's lines."""
    def fail(key, msg):
        raise ScenarioError(source, f"{layer}.{key}", line_of(text, layer, key), msg)

    if not kw["s_min_mm"] < kw["s_m_mm"] < kw["s_max_mm"]:
        key = "s_m_mm" if kw["s_min_mm"] < kw["s_max_mm"] else "s_min_mm"
        fail(key, f"need s_min_mm < s_m_mm < s_max_mm, got {kw['s_min_mm']:g} / {kw['s_m_mm']:g} / {kw['s_max_mm']:g}")
    r, m = kw["r_mm"], kw["m_mm"]
    if not abs(r - m) < kw["s_min_mm"]:
        fail("s_min_mm", f"{kw['s_min_mm']:g} mm is not reachable by a triangle with sides r = {r:g}, m = {m:g} mm "
             f"(needs > |r − m| = {abs(r - m):g} mm)")
    if not kw["s_max_mm"] < r + m:
        fail("s_max_mm", f"{kw['s_max_mm']:g} mm is not reachable by a triangle with sides r = {r:g}, m = {m:g} mm "
             f"(needs < r + m = {r + m:g} mm)")
    lo = kw.get("end_stop_min_mm", kw["s_min_mm"] - 0.5)
    hi = kw.get("end_stop_max_mm", kw["s_max_mm"] + 0.5)
    if lo > kw["s_min_mm"]:
        fail("end_stop_min_mm", f"{lo:g} mm is inside the working range [{kw['s_min_mm']:g}, {kw['s_max_mm']:g}] mm")
    if hi < kw["s_max_mm"]:
        fail("end_stop_max_mm", f"{hi:g} mm is inside the working range [{kw['s_min_mm']:g}, {kw['s_max_mm']:g}] mm")
    if not abs(r - m) < lo:
        fail("end_stop_min_mm" if "end_stop_min_mm" in kw else "s_min_mm",
             f"the retracted end stop {lo:g} mm is not reachable by a triangle with sides r, m (> {abs(r - m):g} mm)")
    if not hi < r + m:
        fail("end_stop_max_mm" if "end_stop_max_mm" in kw else "s_max_mm",
             f"the extended end stop {hi:g} mm is not reachable by a triangle with sides r, m (< {r + m:g} mm)")
    geom = LayerGeometry(layer, **kw)
    from ...core.kinematics import inverse_mm

    for sign in (-1.0, 1.0):   # the working range must be a pose of the table: ±angle_limit inside the end stops
        try:
            inverse_mm(sign * limit_rad, geom)
        except ValueError as exc:
            fail("s_min_mm" if sign < 0 else "s_max_mm", f"the working range ±{math.degrees(limit_rad):g} deg does "
                 f"not fit this layer: {exc}")
    return geom


def load_table(path) -> TableSpec:
    """A table file (ScenarioError on any problem)."""
    path = Path(path)
    return parse_table(read_input_text(path, "a table file"), str(path))


def default_table() -> TableSpec:
    """The default table: ``twin/tables/paper.toml`` (equal to ``PAPER_TABLE``)."""
    return load_table(DEFAULT_TABLE_FILE)


def table_from_parameters(parameters: dict) -> TableSpec:
    """The table of a run from its log's ``parameters`` metadata (dotted keys ``table.…`` with JSON values, as
    ``logsetup.flatten`` writes them); a log written before tables were recorded is of the paper's table.
    ValueError when the recorded description is not a valid table."""
    import json

    prefix = "table."
    flat = {k[len(prefix):]: v for k, v in parameters.items() if k.startswith(prefix)}
    if not flat:
        return PAPER_TABLE
    nested: dict = {}
    for key, text in flat.items():
        *path, last = key.split(".")
        d = nested
        for p in path:
            d = d.setdefault(p, {})
        try:
            d[last] = json.loads(text)
        except (TypeError, ValueError):
            raise ValueError(f"parameters metadata: table.{key} = {str(text)[:40]!r} is not JSON") from None
    return TableSpec.from_dict(nested)


def same_table_or_error(expected: TableSpec, found: TableSpec, what: str) -> None:
    """ValueError naming both tables when ``found`` (the table ``what`` was made for) is not ``expected``."""
    if found == expected:
        return
    if found.name == expected.name:
        raise ValueError(f"{what} was made for a table named {found.name!r} with other dimensions or parts than the "
                         f"table {expected.name!r} given here")
    raise ValueError(f"{what} was made for table {found.name!r}, not for table {expected.name!r} (give --table "
                     f"with the file of {found.name!r}, or identify again on this table)")


def table_of_log(path) -> TableSpec:
    """The table a run's MCAP log was made on (its ``parameters`` metadata, read without the messages);
    ValueError when the log cannot be read or holds no valid table."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            metas = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    except Exception as exc:   # a damaged log: the reader's own error, in one sentence
        raise ValueError(f"{path}: cannot read the log's metadata ({type(exc).__name__}: {exc}); twin verify "
                         "says why") from None
    return table_from_parameters(metas.get("parameters", {}))
