"""``twin fmu build``: the FMUs, HLTST.ssp and HLTST.fmu (``twin.fmu.build``)."""
from __future__ import annotations

import sys
from pathlib import Path

from .options import EXIT_FAIL, EXIT_OK, print_json, table_option


def cmd_fmu_build(args) -> int:
    from ..fmu.build import build_all
    from ..fmu.system_fmu import SystemFmuError
    from ..log.atomic import write_failure

    notes: list[str] = []
    out = args.out or ("build/fmu3" if args.fmi == 3 else "build/fmu")
    try:
        paths = build_all(Path(out), notes, table_option(args), fmi=args.fmi, system=True)
    except OSError as exc:
        print(f"twin: error: {write_failure(exc, out)}", file=sys.stderr)
        return EXIT_FAIL
    except SystemFmuError as exc:   # the FMUs and the SSP are in place; HLTST.fmu is not
        for note in notes:
            print(f"twin: {note}", file=sys.stderr)
        written = ", ".join(str(p) for p in getattr(exc, "paths", {}).values())
        which = f" for {args.table}" if args.table else ""
        print(f"twin: error: HLTST.fmu{which} not built: {exc}. Written: {written}", file=sys.stderr)
        return EXIT_FAIL
    for note in notes:
        print(f"twin: {note}", file=sys.stderr)
    if args.json:
        print_json({k: str(v) for k, v in paths.items()})
    else:
        for name, path in paths.items():
            print(f"{name}: {path}")
    return EXIT_OK


def add_parsers(sub) -> None:
    """``twin fmu build``."""
    f = sub.add_parser("fmu", help="FMU tools")
    fsub = f.add_subparsers(dest="fmu_command", required=True)
    fb = fsub.add_parser("build", help="build SwingTable.fmu, Compensator.fmu, HydraulicCylinder.fmu, HLTST.ssp and "
                                       "HLTST.fmu (the whole table as one FMU, docs/fmus.md)")
    fb.add_argument("--out", default=None, help="output folder (default build/fmu; with --fmi 3: build/fmu3)")
    fb.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                    help="FMI version of the FMUs: 2 (pythonfmu, default) or 3 (pythonfmu3)")
    fb.add_argument("--json", action="store_true")
    fb.add_argument("--table", metavar="FILE",
                    help="HLTST.ssp's parameter set and HLTST.fmu's start values for this table (default "
                         "tables/paper.toml)")
    fb.set_defaults(func=cmd_fmu_build)
