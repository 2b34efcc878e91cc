"""HLTST.fmu: the whole HLTST system as one co-simulation FMU (FMI 2.0 or 3.0).

Built with the FMU container of the FMU Manipulation Toolbox (``fmu-manipulation-toolbox``, Renault, BSD-2-Clause):
its runtime, compiled in the toolbox's wheel (``binaries/linux64/HLTST.so``, ``binaries/win64/HLTST.dll``; FMI
3.0: ``x86_64-linux``, ``x86_64-windows``), loads the three FMUs as six instances (``resources/00`` … ``05``, each
the whole FMU with its own native loaders) and steps them. This module only *describes* the container, from the
description ``HLTST.ssp`` is written from (``ssp.INSTANCES``, ``ssp.connections``, ``ssp.parameter_bindings``):

- the instances in the master's Gauss–Seidel order (``INSTANCES``: compensator, the four cylinders, the table),
  the container's *sequential* mode and its internal step equal to the master's (1 ms): per step each instance
  gets its linked inputs from the instances before it in the same step, steps, and gives its outputs; at
  initialisation the container propagates the links in the same order (the loop of links cut before the
  compensator), each instance leaving initialisation with the outputs of those before it, as
  ``twin.cosim.master.Master.initialize`` does;
- the interface (``interface``): the table's angles, the compensator's targets, the payload and the controller's
  ``delta_r4_mm``, ``delta_r5_mm``, ``mode`` under their own names; every other input that no connection feeds
  (the fault inputs), every output and every parameter as ``<instance>.<variable>`` with the SSP's instance
  names; a table parameter the compensator also has (its geometry, ``L4_mm``, ``L5_mm``: the design dimensions
  the controller uses) is one parameter ``table.<variable>`` that sets both, as the SSP binds both alike;
- the start values: the SSP's parameter bindings where they differ from the FMU's own start value. The container
  applies them itself (``fmi2SetupExperiment`` / ``fmi3EnterInitializationMode``), after anything an importer set
  before; their variables say so in their description (``CONTAINER_START``). Every other variable starts at the
  FMU's own value, so an importer sets it whenever the standard allows;
- the model description, finished here (``finish_model_description``): the container's local copies of the link
  values are dropped (each is an output of the interface under the same name), units and their definitions
  come from the FMUs, and the archive is repacked reproducibly (``reproducible.repack_fmu``).

The container does not implement ``fmi2GetFMUstate`` / ``fmi3GetFMUState``: HLTST.fmu declares
``canGetAndSetFMUstate="false"`` (a state of the system cannot be saved; each of the three FMUs can).
"""
from __future__ import annotations

import contextlib
import logging
import re
import shutil
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

from ..log.atomic import AtomicFile
from .reproducible import repack_fmu
from .ssp import INSTANCES, SOURCES, connections, parameter_bindings
from ..errors import RunError

#: the container's name (its modelIdentifier and file HLTST.fmu)
NAME = "HLTST"
#: the inputs, outputs and parameters with a name of their own: name -> (instance, variable)
TOP_INPUTS = {"target_pitch_rad": ("compensator", "target_pitch_rad"),
              "target_roll_rad": ("compensator", "target_roll_rad"),
              "payload_kg": ("table", "payload_kg")}
TOP_OUTPUTS = {name: ("table", name) for name in ("pitch_rad", "roll_rad", "pitch_measured_rad", "roll_measured_rad")}
TOP_PARAMETERS = {name: ("compensator", name) for name in ("delta_r4_mm", "delta_r5_mm", "mode")}
#: the instance whose parameter of the same name also sets the compensator's (see ``interface``)
SHARED_WITH = ("table", "compensator")
#: the description's note on a variable whose start value the container applies
CONTAINER_START = "[start value applied by the container at initialisation]"
#: FMI 2.0 §2.2.9 / FMI 3.0 §2.4.7.5 structured names, as this interface uses them (identifiers joined by dots)
STRUCTURED_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*\Z")
#: the toolbox this build was written for (``twin fmu build`` says which one it used)
TOOLBOX = "fmu_manipulation_toolbox"
_PLATFORM = {2: ("linux64", "win64"), 3: ("x86_64-linux", "x86_64-windows")}


class SystemFmuError(RunError, RuntimeError):
    """HLTST.fmu could not be built; the message names the cause (the toolbox, an FMU it refused, the table)."""


@dataclass(frozen=True)
class Variable:
    """A variable of one of the three FMUs, as its model description declares it."""

    name: str
    causality: str
    type: str               # "Real" or "Integer" (FMI 3.0: Float64 -> Real, Int32 -> Integer)
    start: str | None
    unit: str | None
    description: str


@dataclass(frozen=True)
class Exposed:
    """A variable of HLTST.fmu: its name, causality, and the (instance, variable) pairs it sets or reads."""

    name: str
    causality: str          # "input", "output" or "parameter"
    targets: tuple          # ((instance, variable), ...): one, or two for a shared parameter


def read_variables(fmu_path: Path) -> tuple[dict[str, Variable], list[ET.Element]]:
    """The variables (name -> Variable, in document order) and the ``<Unit>`` elements of an FMU's model
    description (FMI 2.0 or 3.0)."""
    with zipfile.ZipFile(fmu_path) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    out = {}
    for v in root.find("ModelVariables"):
        if v.tag == "ScalarVariable":   # FMI 2.0: the type is the child element
            child = v[0]
            typ, start, unit = child.tag, child.get("start"), child.get("unit")
        else:
            typ, start, unit = v.tag, v.get("start"), v.get("unit")
        typ = {"Float64": "Real", "Int32": "Integer"}.get(typ, typ)
        causality = v.get("causality", "local")
        if causality == "independent":
            continue
        out[v.get("name")] = Variable(v.get("name"), causality, typ, start, unit, v.get("description", ""))
    units = root.find("UnitDefinitions")
    return out, ([] if units is None else list(units))


def interface(models: dict[str, dict[str, Variable]]) -> list[Exposed]:
    """HLTST.fmu's variables for the instances' ``models`` (instance -> its FMU's variables), in this order: the
    inputs, the outputs, the parameters (each: the named ones first, then by instance in ``INSTANCES`` order and
    by variable in the FMU's order). Raises ValueError for a name clash or a name that is not a structured name."""
    linked = {(b, cb) for _a, _ca, b, cb in connections()}
    own = {target: name for group in (TOP_INPUTS, TOP_OUTPUTS, TOP_PARAMETERS) for name, target in group.items()}
    owner, other = SHARED_WITH
    shared = {n for n, v in models[owner].items() if v.causality == "parameter"
              and models[other].get(n) is not None and models[other][n].causality == "parameter"}
    shared -= {var for inst, var in own if inst in SHARED_WITH}
    groups = {"input": [Exposed(n, "input", (t,)) for n, t in TOP_INPUTS.items()],
              "output": [Exposed(n, "output", (t,)) for n, t in TOP_OUTPUTS.items()],
              "parameter": [Exposed(n, "parameter", (t,)) for n, t in TOP_PARAMETERS.items()]}
    for inst in INSTANCES:
        for var in models[inst].values():
            key = (inst, var.name)
            if key in own or key in linked or var.causality not in groups:
                continue
            if var.name in shared:
                if inst == other:
                    continue       # set through the owner's parameter
                targets = ((owner, var.name), (other, var.name))
            else:
                targets = (key,)
            groups[var.causality].append(Exposed(f"{inst}.{var.name}", var.causality, targets))
    out = groups["input"] + groups["output"] + groups["parameter"]
    seen = set()
    for e in out:
        if e.name in seen:
            raise ValueError(f"HLTST.fmu would have two variables named {e.name!r}")
        if not STRUCTURED_NAME.match(e.name):
            raise ValueError(f"{e.name!r} is not a structured variable name (FMI 2.0 §2.2.9, FMI 3.0 §2.4.7.5)")
        seen.add(e.name)
    for inst, var in own:
        if var not in models[inst]:
            raise ValueError(f"{inst} ({SOURCES[inst]}) has no variable {var!r}")
    return out


def exposed_name(instance: str, variable: str, names) -> str | None:
    """The name under which HLTST.fmu (whose variable names are ``names``) sets or reads ``instance.variable``:
    its own name (``TOP_*``), else ``instance.variable``, else, for a parameter the table shares with the
    compensator, ``table.variable``; None when HLTST.fmu has none (an input fed by a connection)."""
    for group in (TOP_INPUTS, TOP_OUTPUTS, TOP_PARAMETERS):
        for name, target in group.items():
            if target == (instance, variable):
                return name
    for name in (f"{instance}.{variable}", f"{SHARED_WITH[0]}.{variable}" if instance == SHARED_WITH[1] else None):
        if name is not None and name in names:
            return name
    return None


def dangling_inputs(models: dict[str, dict[str, Variable]], exposed: list[Exposed]) -> list[str]:
    """The instances' inputs that neither a connection nor HLTST.fmu's interface feeds (should be none)."""
    fed = {(b, cb) for _a, _ca, b, cb in connections()} | {t for e in exposed for t in e.targets}
    return [f"{inst}.{v.name}" for inst in INSTANCES for v in models[inst].values()
            if v.causality == "input" and (inst, v.name) not in fed]


def _value_text(value) -> str:
    """A start value as the container reads it back exactly (shortest round-trip text; 155.0 as 155)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(int(value))
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _differs(value, start: str | None) -> bool:
    if start is None:
        return True
    return float(value) != float(start) or repr(float(value)) != repr(float(start))   # -0.0 is not 0.0


def start_values(models: dict[str, dict[str, Variable]], bindings: dict) -> dict[tuple[str, str], str]:
    """(instance, variable) -> text of the start value the container applies: each parameter binding (HLTST.ssp's)
    that differs from the FMU's own start value. The parameters the table and the compensator share must be bound
    alike (they are one parameter of HLTST.fmu): ValueError otherwise."""
    owner, other = SHARED_WITH
    for name, value in bindings.get(other, {}).items():
        var = models[other].get(name)
        if var is not None and var.causality == "parameter" and name in bindings.get(owner, {}) and \
                models[owner].get(name) is not None and _value_text(bindings[owner][name]) != _value_text(value):
            raise ValueError(f"{owner}.{name} = {bindings[owner][name]!r} and {other}.{name} = {value!r}: HLTST.fmu "
                             f"sets both from one parameter {owner}.{name}")
    out = {}
    for inst in INSTANCES:
        for name, value in bindings.get(inst, {}).items():
            var = models[inst].get(name)
            if var is None:
                raise ValueError(f"{inst} ({SOURCES[inst]}) has no variable {name!r}")
            if _differs(value, var.start):
                out[(inst, name)] = _value_text(value)
    return out


@contextlib.contextmanager
def _toolbox_log():
    """The toolbox's log records of the block (nothing printed): its errors mean a container that would not run
    as designed (an input left unconnected, no common platform, a refused FMU)."""
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    logger = logging.getLogger(TOOLBOX)
    handler = Keep(logging.WARNING)
    saved = (logger.level, logger.propagate, list(logger.handlers))
    logger.handlers[:] = [handler]
    logger.setLevel(logging.INFO)
    logger.propagate = False
    try:
        yield records
    finally:
        logger.setLevel(saved[0])
        logger.propagate = saved[1]
        logger.handlers[:] = saved[2]


def toolbox_version() -> str:
    """The installed FMU Manipulation Toolbox's version; SystemFmuError when it is missing."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        import fmu_manipulation_toolbox.container  # noqa: F401  (the builder, checked importable)
        return version(TOOLBOX)
    except (ImportError, PackageNotFoundError) as exc:
        raise SystemFmuError(f"the FMU Manipulation Toolbox is not installed ({type(exc).__name__}: {exc}); install "
                             f"it with: python3 -m pip install -c requirements/lock.txt fmu-manipulation-toolbox") \
            from None


def build_system_fmu(target: Path, fmu_paths: dict[str, Path], fmi: int = 2, bindings: dict | None = None,
                     step_s: float = 0.001) -> str:
    """Build HLTST.fmu at ``target`` from the three FMUs (``fmu_paths``: model -> .fmu, all of FMI version ``fmi``)
    with the parameter bindings ``bindings`` (``ssp.parameter_bindings``; None: the default table's). Written
    under a temporary name beside ``target`` and renamed. Returns the note ``twin fmu build`` prints. Raises
    SystemFmuError naming the cause (no toolbox, an FMU or a rule the container refuses)."""
    if fmi not in (2, 3):
        raise ValueError(f"FMI version must be 2 or 3, got {fmi!r}")
    target = Path(target)
    version = toolbox_version()
    from fmu_manipulation_toolbox.container import FMUContainer, FMUContainerError

    try:
        models, units = {}, {}
        for inst in INSTANCES:
            models[inst], unit_list = read_variables(fmu_paths[SOURCES[inst]])
            for u in unit_list:
                units.setdefault(u.get("name"), u)
        exposed = interface(models)
        starts = start_values(models, bindings if bindings is not None else parameter_bindings())
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError) as exc:
        raise SystemFmuError(f"cannot read the FMUs to embed: {type(exc).__name__}: {exc}") from None
    except ValueError as exc:
        raise SystemFmuError(str(exc)) from None
    dangling = dangling_inputs(models, exposed)
    if dangling:
        raise SystemFmuError(f"inputs neither connected nor exposed: {', '.join(dangling)}")
    # the container's work (six FMUs unpacked, about 8 MB) in the system's temporary folder: only the archive
    # goes beside the target
    work = Path(tempfile.mkdtemp(prefix="hltst-system-"))
    try:
        with _toolbox_log() as records:
            try:
                c = FMUContainer(NAME, work, fmi_version=fmi)
                for inst in INSTANCES:       # the order of the configuration: the sequential mode's and init's
                    c.get_fmu(str(Path(fmu_paths[SOURCES[inst]]).resolve()), inst)
                for a, ca, b, cb in connections():
                    c.add_link(a, ca, b, cb)
                for e in exposed:
                    if e.causality == "output":
                        c.add_output(*e.targets[0], e.name)
                    else:
                        for inst, var in e.targets:
                            c.add_input(e.name, inst, var)
                for (inst, var), text in starts.items():
                    c.add_start_value(inst, var, text)
                c.add_implicit_rule(auto_input=False, auto_output=False, auto_link=False)
                c.make_fmu(f"{NAME}.fmu", step_s, sequential=True, mt=False, profiling=False)
            except FMUContainerError as exc:
                raise SystemFmuError(f"the FMU container refused the system: {getattr(exc, 'reason', exc)}") from None
            except OSError:
                raise
            except Exception as exc:   # the toolbox's own errors are not all FMUContainerError (FMUError, ...)
                raise SystemFmuError(f"the FMU container failed: {type(exc).__name__}: {exc}") from None
        problems = [r.getMessage() for r in records if r.levelno >= logging.ERROR]
        if problems:
            raise SystemFmuError("the FMU container refused the system: " + "; ".join(problems))
        built = work / f"{NAME}.fmu"
        with zipfile.ZipFile(built) as z:
            names = set(z.namelist())
        native = _PLATFORM[fmi][0]
        if sys.platform.startswith("linux") and f"binaries/{native}/{NAME}.so" not in names:
            raise SystemFmuError(f"the FMU container has no binaries/{native} runtime for this system "
                                 f"(the FMUs' platforms: see the toolbox's log)")
        starts_by_name = {e.name for e in exposed if any(t in starts for t in e.targets)}
        license_text = _toolbox_license()
        repack_fmu(built, lambda entries: _finish(entries, exposed, models, units, starts_by_name, fmi, version,
                                                  license_text))
        with open(built, "rb") as src, AtomicFile(target) as dst:   # an OSError of the write names the target
            for block in iter(lambda: src.read(1 << 20), b""):
                dst.write(block)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    counts = {k: sum(e.causality == k for e in exposed) for k in ("input", "output", "parameter")}
    runtimes = sorted(n for n in names if re.fullmatch(rf"binaries/[^/]+/{NAME}\.(so|dll|dylib)", n))
    untried = "; the Windows one not run here" if any(n.endswith(".dll") for n in runtimes) else ""
    return (f"{NAME}.fmu: the system as one FMI {fmi}.0 co-simulation FMU, built with the FMU Manipulation Toolbox "
            f"{version}'s container (its runtime: {', '.join(runtimes)}{untried}): {len(INSTANCES)} instances "
            f"stepped in the master's order at {step_s * 1e3:g} ms; {counts['input']} inputs, {counts['output']} "
            f"outputs, {counts['parameter']} parameters ({len(starts_by_name)} with a start value the container "
            f"applies)")


def _toolbox_license() -> str | None:
    try:
        from importlib.metadata import distribution

        dist = distribution(TOOLBOX)
        for f in dist.files or ():
            if f.name.upper().startswith("LICENSE"):
                return f.read_text(encoding="utf-8")
    except Exception:
        return None
    return None


def _finish(entries: dict, exposed, models, units, starts_by_name, fmi, version, license_text) -> None:
    entries["modelDescription.xml"] = finish_model_description(entries["modelDescription.xml"], exposed, models,
                                                               units, starts_by_name, fmi, version)
    entries["documentation/index.html"] = documentation_html(entries["modelDescription.xml"], version)
    if license_text:
        entries["documentation/licenses/fmu-manipulation-toolbox.txt"] = (
            f"binaries/ of HLTST.fmu hold the FMU container runtime of the FMU Manipulation Toolbox {version}\n"
            f"(https://github.com/grouperenault/fmu_manipulation_toolbox), under this license:\n\n"
            + license_text).encode("utf-8")


def finish_model_description(xml: bytes, exposed: list[Exposed], models, units: dict, starts_by_name: set,
                             fmi: int, version: str) -> bytes:
    """The container's model description, finished: its local variables (one per link, named like the output
    of the interface that carries the same value) dropped, and in FMI 2.0 its explicit ``time`` (FMI 2.0 has an
    implicit one; the FMI Library in libcosim reports the explicit one, which has no start value, as an error) and the
    ``ModelStructure`` indices renumbered;
    the FMUs' units on every variable and their ``UnitDefinitions``; descriptions that say which parameter sets
    two instances and which start value the container applies; author, license and description of this
    project."""
    root = ET.fromstring(xml)
    by_name = {e.name: e for e in exposed}
    mv = root.find("ModelVariables")
    outputs = {e.name for e in exposed if e.causality == "output"}
    for v in list(mv):
        if v.get("causality") == "local":
            if v.get("name") not in outputs:
                raise SystemFmuError(f"the container's local {v.get('name')!r} is no output of the interface")
            mv.remove(v)
    used = set()
    for v in list(mv):
        name = v.get("name")
        typed = v[0] if v.tag == "ScalarVariable" else v
        if name == "time":
            if fmi == 2:   # implicit in FMI 2.0; libcosim's FMI Library reports an explicit one as an error
                mv.remove(v)
            else:          # FMI 3.0: exactly one independent variable
                typed.set("unit", "s")
                used.add("s")
            continue
        e = by_name.get(name)
        if e is None:
            raise SystemFmuError(f"the container declares {name!r}, which the interface does not")
        inst, var = e.targets[0]
        meta = models[inst][var]
        if meta.unit and typed.tag in ("Real", "Float64"):
            typed.set("unit", meta.unit)
            used.add(meta.unit)
        desc = meta.description
        if len(e.targets) > 1:
            desc += f" (sets the {' and the '.join(i for i, _ in e.targets)}'s {var})"
        if name in starts_by_name:
            desc += " " + CONTAINER_START
        v.set("description", desc)
    ud = ET.Element("UnitDefinitions")
    for name in sorted(used):
        unit = units.get(name)
        ud.append(ET.fromstring(ET.tostring(unit)) if unit is not None else ET.Element("Unit", {"name": name}))
    old = root.find("UnitDefinitions")
    if old is not None:
        root.remove(old)
    root.insert(list(root).index(root.find("CoSimulation")) + 1, ud)
    if fmi == 2:   # <Unknown index>: 1-based positions in ModelVariables, which changed
        ms = root.find("ModelStructure")
        for child in list(ms):
            ms.remove(child)
        positions = [i for i, v in enumerate(mv, start=1) if v.get("causality") == "output"]
        for section in ("Outputs", "InitialUnknowns"):
            s = ET.SubElement(ms, section)
            for i in positions:
                ET.SubElement(s, "Unknown", {"index": str(i)})
    root.set("author", "hltst-twin")
    root.set("license", "MIT (the models); BSD-2-Clause (binaries/: the FMU Manipulation Toolbox container runtime, "
                        "documentation/licenses/)")
    root.set("copyright", "hltst-twin (the models); Renault SAS (the container runtime)")
    root.set("description", "HLTST heavy-load swing table as one FMU: compensator, four hydraulic cylinders and the "
                            "table (SwingTable, Compensator, HydraulicCylinder), stepped in this order at 1 ms by "
                            f"the FMU Manipulation Toolbox {version} container")
    root.set("version", "0.1.0")
    ET.indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"




_COLUMNS = ("variable", "causality", "type", "unit", "start", "description")


def interface_rows(model_description: bytes) -> list[dict]:
    """HLTST.fmu's interface from its model description (FMI 2.0 or 3.0): one row (``_COLUMNS``) per variable in
    the model description's order, the four cylinders' variables of one name in one row (``cyl_*.x``, the start
    values per layer when they differ); a start value the container applies is marked †."""
    root = ET.fromstring(model_description)
    rows, groups = [], {}
    cyl = re.compile(r"(cyl_(pitch|roll)_[12])\.(.+)\Z")
    for v in root.find("ModelVariables"):
        if v.get("causality") == "independent":
            continue
        typed = v[0] if v.tag == "ScalarVariable" else v
        desc = v.get("description", "")
        applied = desc.endswith(CONTAINER_START)
        start = typed.get("start")
        row = {"variable": v.get("name"), "causality": v.get("causality"),
               "type": {"Float64": "Real", "Int32": "Integer"}.get(typed.tag, typed.tag), "unit": typed.get("unit", ""),
               "start": "" if start is None else start + (" †" if applied else ""),
               "description": desc[: -len(CONTAINER_START)].rstrip() if applied else desc}
        m = cyl.match(v.get("name"))
        if m is None:
            rows.append(row)
            continue
        key = (m.group(3), row["causality"])
        if key not in groups:
            groups[key] = {**row, "variable": f"cyl_*.{m.group(3)}", "starts": {}}
            rows.append(groups[key])
        groups[key]["starts"][m.group(1)] = (m.group(2), row["start"])
    for row in rows:
        starts = row.pop("starts", None)
        if starts and len({s for _, s in starts.values()}) > 1:
            by_layer = {}
            for layer, s in starts.values():
                by_layer.setdefault(layer, set()).add(s)
            if all(len(s) == 1 for s in by_layer.values()):
                row["start"] = ", ".join(f"{layer} {next(iter(s))}" for layer, s in by_layer.items())
            else:
                row["start"] = ", ".join(f"{inst} {s}" for inst, (_, s) in starts.items())
    return rows


def interface_markdown(model_description: bytes) -> str:
    """``interface_rows`` as a Markdown table (the one in docs/fmus.md)."""
    lines = ["| " + " | ".join(_COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    for row in interface_rows(model_description):
        cells = {**row, "variable": f"`{row['variable']}`", "description": row["description"].replace("|", "\\|")}
        lines.append("| " + " | ".join(cells[c] for c in _COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def documentation_html(model_description: bytes, version: str) -> bytes:
    """HLTST.fmu's ``documentation/index.html``: what it is, what it cannot do, its interface."""
    from html import escape

    root = ET.fromstring(model_description)
    fmi = root.get("fmiVersion")
    rows = "\n".join("<tr>" + "".join(f"<td>{escape(r[c])}</td>" for c in _COLUMNS) + "</tr>"
                     for r in interface_rows(model_description))
    head = "".join(f"<th>{c}</th>" for c in _COLUMNS)
    text = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>HLTST.fmu</title></head><body>
<h1>HLTST.fmu: the heavy-load swing table as one FMU (FMI {escape(fmi)} co-simulation)</h1>
<p>{escape(root.get("description", ""))}. Built by <code>twin fmu build</code> of hltst-twin from the description of
its HLTST.ssp: the instances compensator, cyl_pitch_1, cyl_pitch_2, cyl_roll_1, cyl_roll_2 and table, stepped in
this order at the internal step of 1 ms (a longer communication step is done as steps of 1 ms). The FMU container
runtime in binaries/ is the FMU Manipulation Toolbox {escape(version)}'s (licenses/); each instance is a whole FMU
in resources/00 to 05, which starts a CPython 3 with numpy found on the machine (HLTST_FMU_PYTHON names one).</p>
<p><b>No FMU state:</b> the container does not implement getting, setting or serialising the FMU state
(canGetAndSetFMUstate is false); the calls return an error.</p>
<p><b>Start values the container applies</b> (marked &#8224;): it sets them when initialisation begins
(fmi2SetupExperiment / fmi3EnterInitializationMode), after anything set before; to change one of them, set it in
Initialization Mode. Every other parameter keeps what the importer sets.</p>
<p>Set <code>mode</code> (0 linear, 1 nominal, 2 compensated, 3 extended, 4 load_aware) and the identified
<code>delta_r4_mm</code>, <code>delta_r5_mm</code> (twin identify) before initialisation; drive
<code>target_pitch_rad</code>, <code>target_roll_rad</code> and <code>payload_kg</code>. cyl_* stands for the four
cylinders.</p>
<table border="1" cellspacing="0" cellpadding="3"><tr>{head}</tr>
{rows}
</table></body></html>
"""
    return text.encode("utf-8")
