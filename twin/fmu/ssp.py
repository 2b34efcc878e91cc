"""The HLTST system as an SSP 1.0 System Structure Package (``HLTST.ssp``).

One table, one compensator and four cylinders, every connection, and parameter bindings (one inline
``ssv:ParameterSet`` named "default" per component, which libcosim and Ecos apply). The FMUs are packed
under ``resources/``. Our own master reads the same file (``twin.cosim.ssp``).
"""
from __future__ import annotations

import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, indent, tostring

from ..core.geometry import CYLINDER_KEYS, PAPER_TABLE, PlantParams, TableSpec
from .common import FMUS
from .reproducible import ZIP_DATE

NS = {
    "xmlns:ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "xmlns:ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "xmlns:ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "xmlns:osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}


CYLINDERS = {  # instance -> (layer, side)
    "cyl_pitch_1": ("pitch", 1),
    "cyl_pitch_2": ("pitch", 2),
    "cyl_roll_1": ("roll", 1),
    "cyl_roll_2": ("roll", 2),
}
#: every instance, in the master's Gauss–Seidel order (as the SSP lists them), and the FMU (model) of each
INSTANCES = ("compensator", *CYLINDERS, "table")
SOURCES = {"compensator": "Compensator", **{c: "HydraulicCylinder" for c in CYLINDERS}, "table": "SwingTable"}


def connections() -> list[tuple[str, str, str, str]]:
    """(start element, start connector, end element, end connector) of every connection."""
    out = []
    for inst, (layer, side) in CYLINDERS.items():
        out.append(("compensator", f"cmd_{layer}_side{side}_mm", inst, "length_cmd_mm"))
        out.append((inst, "length_mm", "table", f"len_{layer}_side{side}_mm"))
        out.append(("table", f"force_{layer}_side{side}_N", inst, "load_N"))
        for ch in ("a", "b"):
            out.append((inst, f"p_{ch}_Pa", "compensator", f"p_{ch}_{layer}_side{side}_Pa"))
        out.append((inst, "velocity_mm_s", "compensator", f"velocity_{layer}_side{side}_mm_s"))
    return out


def parameter_bindings(plant: PlantParams | None = None, payload_kg: float = 0.0, mode: int = 0,
                       delta_r4_mm: float = 0.0, delta_r5_mm: float = 0.0,
                       table: TableSpec = PAPER_TABLE) -> dict[str, dict[str, object]]:
    """Parameter values per instance for ``table`` (ints stay ints: they are FMI Integers): its geometry in the
    table and the compensator, its end stops and hydraulics in the cylinders; ``plant`` defaults to the
    table's own (``TableSpec.plant_params``)."""
    plant = plant or table.plant_params()
    geometry = {f"{layer}_{k}": getattr(g, k) for layer, g in table.layers.items()
                for k in ("r_mm", "m_mm", "s_m_mm", "s_max_mm", "s_min_mm", "l_mm")}
    table_values = dict(geometry)
    for k in ("delta_pitch_side1_mm", "delta_pitch_side2_mm", "delta_roll_side1_mm", "delta_roll_side2_mm",
              "L4_mm", "L5_mm", "contact_stiffness_N_per_mm", "incl_bias_pitch_deg", "incl_bias_roll_deg",
              "incl_noise_deg", "incl_quantum_deg"):
        table_values[k] = float(getattr(plant, k))
    table_values["pulleys_per_side"] = int(plant.pulleys_per_side)
    table_values["seed"] = int(plant.seed)
    table_values["payload_kg"] = float(payload_kg)
    comp = dict(geometry)
    for layer, g in table.layers.items():
        comp[f"{layer}_end_stop_min_mm"], comp[f"{layer}_end_stop_max_mm"] = g.end_stop_min_mm, g.end_stop_max_mm
    comp.update(L4_mm=table.pitch.L_mm, L5_mm=table.roll.L_mm, delta_r4_mm=delta_r4_mm, delta_r5_mm=delta_r5_mm,
                bore_mm=table.cylinder.bore_mm, rod_mm=table.cylinder.rod_mm, mode=int(mode))
    out = {"compensator": comp, "table": table_values}
    for inst, (layer, _side) in CYLINDERS.items():
        cyl = table.cylinder_params(layer)
        out[inst] = {"length_min_mm": cyl.length_min_mm, "length_max_mm": cyl.length_max_mm,
                     "length_start_mm": cyl.length_start_mm, "length_cmd_mm": cyl.length_start_mm,
                     **{k: float(getattr(cyl, k)) for k in CYLINDER_KEYS}}
    return out


def _connectors_by_instance() -> dict[str, list[tuple[str, str]]]:
    conns: dict[str, list[tuple[str, str]]] = {}
    for a, ca, b, cb in connections():
        conns.setdefault(a, []).append((ca, "output"))
        conns.setdefault(b, []).append((cb, "input"))
    conns["compensator"] += [("target_pitch_rad", "input"), ("target_roll_rad", "input")]
    conns["table"] += [("payload_kg", "input"), ("pitch_rad", "output"), ("roll_rad", "output"),
                       ("pitch_measured_rad", "output"), ("roll_measured_rad", "output")]
    return conns


def ssd_xml(bindings: dict[str, dict[str, object]], step_size_s: float = 0.001, stop_time_s: float = 1.0) -> bytes:
    root = Element("ssd:SystemStructureDescription", {**NS, "version": "1.0", "name": "HLTST"})
    system = SubElement(root, "ssd:System", {"name": "HLTST", "description": "heavy-load swing table, pitch and roll"})
    elements = SubElement(system, "ssd:Elements")
    conns = _connectors_by_instance()
    for inst in INSTANCES:
        comp = SubElement(elements, "ssd:Component", {"name": inst, "type": "application/x-fmu-sharedlibrary",
                                                      "source": f"resources/{SOURCES[inst]}.fmu"})
        cs = SubElement(comp, "ssd:Connectors")
        for name, kind in conns[inst]:
            c = SubElement(cs, "ssd:Connector", {"name": name, "kind": kind})
            SubElement(c, "ssc:Real")
        pb = SubElement(SubElement(comp, "ssd:ParameterBindings"), "ssd:ParameterBinding")
        pset = SubElement(SubElement(pb, "ssd:ParameterValues"), "ssv:ParameterSet",
                          {"version": "1.0", "name": "default"})
        params = SubElement(pset, "ssv:Parameters")
        for name, value in bindings[inst].items():
            p = SubElement(params, "ssv:Parameter", {"name": name})
            if isinstance(value, int):
                SubElement(p, "ssv:Integer", {"value": str(value)})
            else:
                SubElement(p, "ssv:Real", {"value": repr(float(value))})
    cx = SubElement(system, "ssd:Connections")
    for a, ca, b, cb in connections():
        SubElement(cx, "ssd:Connection", {"startElement": a, "startConnector": ca, "endElement": b,
                                          "endConnector": cb})
    de = SubElement(root, "ssd:DefaultExperiment", {"startTime": "0.0", "stopTime": repr(float(stop_time_s))})
    ann = SubElement(SubElement(de, "ssd:Annotations"), "ssc:Annotation", {"type": "com.opensimulationplatform"})
    SubElement(SubElement(ann, "osp:Algorithm"), "osp:FixedStepAlgorithm", {"baseStepSize": repr(step_size_s)})
    indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="utf-8") + b"\n"


def write_ssp(path: Path, fmu_paths: dict[str, Path], bindings: dict | None = None, step_size_s: float = 0.001) -> Path:
    """Write HLTST.ssp (SystemStructure.ssd + resources/*.fmu) reproducibly (fixed zip timestamps)."""
    path = Path(path)
    bindings = bindings or parameter_bindings()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(zipfile.ZipInfo("SystemStructure.ssd", ZIP_DATE), ssd_xml(bindings, step_size_s))
        for spec in FMUS:
            info = zipfile.ZipInfo(f"resources/{spec.model}.fmu", ZIP_DATE)
            z.writestr(info, Path(fmu_paths[spec.model]).read_bytes(), compress_type=zipfile.ZIP_STORED)
    return path
