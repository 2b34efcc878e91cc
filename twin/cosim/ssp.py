"""Reading an SSP 1.0 package (or a bare .ssd) into a plain system description.

Only what a fixed-step master needs: components (name, FMU path, parameter values of the first parameter
set, as libcosim and Ecos apply it), connections, and the default experiment's step size if annotated.
Knows nothing of the table.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET
from ..errors import InputError

SSD = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
SSV = "{http://ssp-standard.org/SSP1/SystemStructureParameterValues}"
SSC = "{http://ssp-standard.org/SSP1/SystemStructureCommon}"
OSP = "{http://opensimulationplatform.com/SSP/OSPAnnotations}"


class SspError(InputError, ValueError):
    """The package is not a system this master can run; the message says why."""


@dataclass
class Component:
    name: str
    fmu_path: Path
    parameters: dict = field(default_factory=dict)   # name -> float | int | bool | str


@dataclass(frozen=True)
class Connection:
    start_element: str
    start_connector: str
    end_element: str
    end_connector: str


@dataclass
class SystemDescription:
    name: str
    components: dict          # name -> Component, in document order
    connections: list
    step_size_s: float | None = None
    source: Path | None = None


def _param_value(node: ET.Element):
    for tag, conv in (("Real", float), ("Integer", int), ("Boolean", lambda v: v.lower() == "true"), ("String", str)):
        child = node.find(SSV + tag)
        if child is not None:
            return conv(child.get("value"))
    raise SspError(f"parameter {node.get('name')!r} has no Real/Integer/Boolean/String value")


def read_ssd(ssd_path: Path, base_dir: Path | None = None) -> SystemDescription:
    ssd_path = Path(ssd_path)
    base_dir = base_dir or ssd_path.parent
    try:
        root = ET.parse(ssd_path).getroot()
    except ET.ParseError as exc:
        raise SspError(f"{ssd_path}: not valid XML: {exc}") from None
    if root.tag != SSD + "SystemStructureDescription":
        raise SspError(f"{ssd_path}: root element is {root.tag}, expected ssd:SystemStructureDescription")
    system = root.find(SSD + "System")
    if system is None:
        raise SspError(f"{ssd_path}: no ssd:System")
    components = {}
    for comp in system.iter(SSD + "Component"):
        name, source = comp.get("name"), comp.get("source")
        if not name or not source:
            raise SspError(f"{ssd_path}: a component lacks name or source")
        params = {}
        pset = comp.find(f"{SSD}ParameterBindings/{SSD}ParameterBinding/{SSD}ParameterValues/{SSV}ParameterSet")
        if pset is not None:
            for p in pset.iter(SSV + "Parameter"):
                params[p.get("name")] = _param_value(p)
        fmu = (base_dir / source).resolve()
        if not fmu.exists():
            raise SspError(f"{ssd_path}: component {name!r}: FMU {source} not found")
        components[name] = Component(name, fmu, params)
    connections = []
    for c in system.iter(SSD + "Connection"):
        conn = Connection(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
        for el in (conn.start_element, conn.end_element):
            if el not in components:
                raise SspError(f"{ssd_path}: connection refers to unknown component {el!r}")
        connections.append(conn)
    step = None
    fixed = root.find(f"{SSD}DefaultExperiment/{SSD}Annotations/{SSC}Annotation/{OSP}Algorithm/{OSP}FixedStepAlgorithm")
    if fixed is not None and fixed.get("baseStepSize"):
        step = float(fixed.get("baseStepSize"))
    return SystemDescription(root.get("name", system.get("name", "system")), components, connections, step, ssd_path)


def read_ssp(path: Path, extract_dir: Path | None = None) -> SystemDescription:
    """Read an .ssp archive (extracted into ``extract_dir`` or a cache folder keyed by its hash) or an .ssd."""
    path = Path(path)
    if path.suffix == ".ssd":
        return read_ssd(path)
    if not zipfile.is_zipfile(path):
        raise SspError(f"{path}: not an SSP archive (zip)")
    if extract_dir is None:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        extract_dir = Path(tempfile.gettempdir()) / f"twin-ssp-{digest}"
    extract_dir = Path(extract_dir)
    ssd = extract_dir / "SystemStructure.ssd"
    if not ssd.exists():
        # extract next to the target and rename: processes that open the same package at once never see
        # a half-written folder
        extract_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=extract_dir.name + ".part-", dir=extract_dir.parent))
        with zipfile.ZipFile(path) as z:
            for name in z.namelist():
                target = (tmp / name).resolve()
                if not str(target).startswith(str(tmp.resolve())):
                    raise SspError(f"{path}: entry {name!r} points outside the package")
            z.extractall(tmp)
        try:
            os.rename(tmp, extract_dir)
        except OSError:  # another process was first
            shutil.rmtree(tmp, ignore_errors=True)
    if not ssd.exists():
        raise SspError(f"{path}: no SystemStructure.ssd in the package")
    desc = read_ssd(ssd, extract_dir)
    desc.source = path
    return desc
