"""Byte-reproducible FMU archives.

pythonfmu stamps every build with a time-based GUID, the build time and the files' modification times. An
MCAP log attaches the FMUs it ran, and the same scenario must give a byte-identical log, so after building we
repack each FMU: fixed zip timestamps, sorted entries, generationDateAndTime fixed, and a GUID derived from
the content (uuid5 of the SHA-256 over every file, with the GUID itself blanked).
"""
from __future__ import annotations

import hashlib
import re
import uuid
import zipfile
from pathlib import Path

ZIP_DATE = (2025, 1, 1, 0, 0, 0)
GENERATION_DATE = "2025-01-01T00:00:00+00:00"
_GUID_RE = re.compile(rb'(guid|instantiationToken)="[^"]*"')   # FMI 2.0 guid, FMI 3.0 instantiationToken
_DATE_RE = re.compile(rb'generationDateAndTime="[^"]*"')


def repack_fmu(path: Path, transform=None) -> str:
    """Rewrite the FMU at ``path`` reproducibly; returns its new GUID.

    ``transform(entries)``, if given, may change the archive's files (name → bytes) in place first.
    """
    path = Path(path)
    with zipfile.ZipFile(path) as z:
        entries = {i.filename: z.read(i) for i in z.infolist() if not i.is_dir()}
    if transform is not None:
        transform(entries)
    md = entries["modelDescription.xml"]
    md = _DATE_RE.sub(f'generationDateAndTime="{GENERATION_DATE}"'.encode(), md)
    h = hashlib.sha256()
    for name in sorted(entries):
        data = _GUID_RE.sub(rb'\1=""', md) if name == "modelDescription.xml" else entries[name]
        h.update(name.encode() + b"\0" + hashlib.sha256(data).digest())
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_OID, h.hexdigest())) + "}"
    entries["modelDescription.xml"] = _GUID_RE.sub(rb'\1="' + guid.encode() + b'"', md, count=1)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, ZIP_DATE)
            info.external_attr = 0o644 << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, entries[name])
    return guid
