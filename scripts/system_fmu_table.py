"""Regenerate HLTST.fmu's interface table in docs/fmus.md from the FMU's model description (never edited by hand).

    python3 -m twin.cli fmu build && python3 scripts/system_fmu_table.py build/fmu/HLTST.fmu

Replaces what lies between ``<!-- hltst-fmu-interface:begin -->`` and ``<!-- hltst-fmu-interface:end -->`` in
docs/fmus.md (``--doc`` for another file) with ``twin.fmu.system_fmu.interface_markdown`` of the FMU; written
atomically (temp name + rename). Bad input: exit 2 with ``FILE: message``. tests/test_system_fmu.py checks that the
table is the model description's.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- hltst-fmu-interface:begin -->", "<!-- hltst-fmu-interface:end -->"


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT))
    from twin.fmu.system_fmu import interface_markdown

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("fmu", help="HLTST.fmu (twin fmu build writes it)")
    p.add_argument("--doc", default=str(ROOT / "docs" / "fmus.md"), help="the Markdown file to update")
    args = p.parse_args(argv)
    try:
        with zipfile.ZipFile(args.fmu) as z:
            table = interface_markdown(z.read("modelDescription.xml"))
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        print(f"{args.fmu}: not an FMU with a model description ({exc})", file=sys.stderr)
        return 2
    doc = Path(args.doc)
    text = doc.read_text(encoding="utf-8")
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        print(f"{doc}: needs one {BEGIN} … {END} block", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    new = f"{head}{BEGIN}\n{table}{END}{tail}"
    fd, tmp = tempfile.mkstemp(prefix=f".{doc.name}.", dir=doc.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new)
        os.replace(tmp, doc)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
