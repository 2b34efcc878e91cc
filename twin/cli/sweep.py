"""``twin sweep`` and ``twin bench``: many campaigns on Dask (``twin.runner.sweep``), and the side-by-side
benchmarks of bench/ (docs/speed.md)."""
from __future__ import annotations

import sys
from pathlib import Path

from .options import EXIT_FAIL, EXIT_OK, BadInput, bounded, print_json, sign_key


DEFAULT_SWEEP = Path(__file__).resolve().parents[1] / "scenarios" / "sweep_tolerance.toml"


def cmd_sweep(args) -> int:
    from ..runner.sweep.sweep import load_sweep, run_sweep, summary_lines

    if args.workers is not None and args.scheduler:
        raise BadInput("give --workers or --scheduler, not both")
    if args.samples is not None and args.samples < 1:
        raise BadInput("--samples must be >= 1")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise BadInput("--workers must be 1 … 256 (local worker processes)")
    sweep = load_sweep(Path(args.sweep) if args.sweep else DEFAULT_SWEEP, args.samples, args.table)
    summary = run_sweep(sweep, Path(args.out), args.workers, args.scheduler,
                        progress=not args.json and sys.stderr.isatty(), sign_key=sign_key(args))
    if args.json:
        print_json(summary)
    else:
        print("\n".join(summary_lines(summary)))
    return EXIT_OK if summary["failed"] == 0 else EXIT_FAIL



def cmd_bench(args) -> int:
    root = Path(__file__).resolve().parents[2]
    if not (root / "bench" / "benchmarks.py").exists():
        raise BadInput(f"no bench/ folder next to the package ({root}); run from a source checkout")
    sys.path.insert(0, str(root))
    from bench.benchmarks import run_all, table

    results = run_all(quick=args.quick)
    if args.json:
        print_json(results)
    else:
        print(table(results))
    return EXIT_OK



def add_parsers(sub) -> None:
    """``twin sweep``."""
    sw = sub.add_parser("sweep", help="many manufactured tables, one campaign each, on Dask distributed")
    sw.add_argument("sweep", nargs="?", default=None, help="sweep TOML (default scenarios/sweep_tolerance.toml)")
    sw.add_argument("--samples", type=bounded("sweep --samples", int), default=None, help="tables per tolerance class")
    sw.add_argument("--workers", type=bounded("sweep --workers", int), default=None, help="local worker processes (default: one per core)")
    sw.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (tcp://host:8786)")
    sw.add_argument("--out", default="logs", help="output root (default logs)")
    sw.add_argument("--json", action="store_true")
    sw.add_argument("--table", metavar="FILE", help="run every campaign on this table (default: the base scenario's)")
    sw.add_argument("--sign-key", metavar="PRIVATE", help="sign every table's log with this Ed25519 private key "
                                                          "(the path must be readable by the workers)")
    sw.set_defaults(func=cmd_sweep)

def add_bench_parser(sub) -> None:
    """``twin bench``."""
    b = sub.add_parser("bench", help="side-by-side benchmarks (docs/speed.md); prints ratios measured in this run")
    b.add_argument("--quick", action="store_true", help="smaller sizes (about a minute)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)

