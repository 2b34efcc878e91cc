"""``twin verify``, ``twin audit``, ``twin replay`` and ``twin keygen``: the commands that read (and sign) a
run's MCAP log (the work is in ``twin.log`` and ``twin.runner.logtools``)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

from .options import EXIT_FAIL, EXIT_OK, BadInput, existing_file, print_json


def cmd_verify(args) -> int:
    from ..log.recover import check_target
    from ..log.verify import recover, verify

    path = existing_file(args.log)
    if args.recover:
        check_target(path, Path(args.recover))  # before any work: never overwrite, folder must exist
    public_key = None
    if args.key:
        from ..log.signing import SigningError, load_public_key

        try:
            public_key = load_public_key(Path(args.key))
        except SigningError as exc:
            raise BadInput(f"--key {exc}") from None
    checks = verify(path, public_key)
    ok = all(c.ok for c in checks)
    out = {"log": str(path), "ok": ok, "checks": [c.__dict__ for c in checks]}
    if args.recover:
        out["recovered"] = recover(path, Path(args.recover))
    if args.json:
        print_json(out)
    else:
        for c in checks:
            print(f"{'PASS' if c.ok else 'FAIL'} {c.name:<12s} {c.detail}")
        if args.recover:
            r = out["recovered"]
            print(f"recovered {r['messages']} messages from {r['chunks']} intact chunks and {r['attachments']} "
                  f"attachments into {r['out']} (manifest {Path(r['manifest']).name})")
            for d in r["damaged_regions"]:
                print(f"  damaged bytes {d['start']}–{d['end']}: {d['why']}")
            for topic, e in r["lost"].items():
                ranges = ", ".join(_ns_range(a, b) for a, b in e["time_ranges_ns"][:4])
                print(f"  lost {e['messages']} messages on {topic}" + (f" at {ranges}" if ranges else ""))
            if r["attachments_lost"]:
                print(f"  lost attachments: {', '.join(r['attachments_lost'])}")
            if not r["lost"]:
                print("  no messages lost" + (" before the truncation" if r["truncated"] else ""))
            if r["truncated"]:
                t = r["last_time_ns"]
                print("  the file is truncated: what it held after " +
                      ("its start" if t is None else f"t = {t / 1e9:.3f} s") + " is unknown")
        rec = next((c for c in checks if c.name == "recovered"), None)
        note = f"; {rec.detail.split(';')[0]}" if rec is not None and ok else ""
        print(f"verdict: {'OK' if ok else 'FAILED'} ({path}{note})")
    return EXIT_OK if ok else EXIT_FAIL


def _ns_range(a, b) -> str:
    def s(t, edge):
        return edge if t is None else f"{t / 1e9:.3f}"

    return f"{s(a, 'start')}–{s(b, 'end of file')} s"


def cmd_replay(args) -> int:
    from ..log.fastreader import readable
    from ..runner.logtools.replay_scene import replay

    path = existing_file(args.log)
    problem = readable(path)
    if problem:
        raise BadInput(f"{path}: cannot read the log ({problem}); twin verify says why, --recover repairs it")
    if args.every is not None and args.rate is not None:
        raise BadInput("give --every or --rate, not both")
    if args.every is not None and not 1 <= args.every <= 10**9:
        raise BadInput(f"--every must be an integer in [1, 1e9], got {args.every}")
    if args.rate is not None and not (0 < args.rate <= 1e9):
        raise BadInput(f"--rate must be a number of Hz in (0, 1e9], got {args.rate}")
    if args.save:
        folder = Path(args.save).resolve().parent
        if not folder.is_dir():
            raise BadInput(f"--save {args.save}: no folder {folder}")
        if not os.access(folder, os.W_OK):
            raise BadInput(f"--save {args.save}: cannot write in {folder}")
    from ..log.fastreader import DamagedLog
    from ..log.reader import ForeignEncoding

    try:
        result = replay(path, Path(args.save) if args.save else None, every=args.every, rate_hz=args.rate)
    except (DamagedLog, ForeignEncoding) as exc:  # a damaged chunk or a channel twin cannot decode: nothing kept
        raise BadInput(str(exc) if str(exc).startswith(str(path)) else f"{path}: {exc}") from None
    except RuntimeError as exc:  # the Rerun SDK reports file errors as RuntimeError
        print(f"twin: error: the recording could not be written: {exc}", file=sys.stderr)
        return EXIT_FAIL
    if args.json:
        print_json(result)
    else:
        print(f"wrote {result['rrd']}" + (" and opened the viewer" if result["viewer"] else ""))
    return EXIT_OK


def cmd_audit(args) -> int:
    from ..runner.logtools.audit import audit, human_text

    path = existing_file(args.log)
    result = audit(path, resimulate=not args.no_resimulate)
    if args.json:
        print_json(result)
    else:
        print(human_text(result))
    return EXIT_OK if result["ok"] else EXIT_FAIL


def cmd_keygen(args) -> int:
    from ..log.signing import keygen

    private, public = keygen(Path(args.folder))
    if args.json:
        print_json({"private_key": str(private), "public_key": str(public)})
    else:
        print(f"private key: {private} (mode 0600; keep it secret, sign with --sign-key {private})")
        print(f"public key:  {public} (give it to whoever verifies: twin verify LOG --key {public})")
    return EXIT_OK



def add_parsers(sub) -> None:
    """``twin verify``, ``twin audit``, ``twin replay``."""
    v = sub.add_parser("verify", help="audit an MCAP log: CRCs, summary, counts, sequence, hashes, manifest")
    v.add_argument("log")
    v.add_argument("--recover", metavar="OUT.mcap", help="write every readable message into a new file")
    v.add_argument("--key", metavar="PUBLIC", help="also require a valid Ed25519 signature by this public key "
                                                   "(twin keygen; the log's <stem>.sig.json)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_verify)

    au = sub.add_parser("audit", help="rebuild a run's fit and tables from the log's raw signals and compare "
                                      "with its attached report (exit 1 on a mismatch)")
    au.add_argument("log")
    au.add_argument("--json", action="store_true")
    again = au.add_mutually_exclusive_group()
    again.add_argument("--resimulate", action="store_true",
                       help="re-execute the attached FMUs with the logged parameters and inputs and compare every "
                            "/fmu/* value bit for bit (the default)")
    again.add_argument("--no-resimulate", action="store_true", help="skip the re-execution")
    au.set_defaults(func=cmd_audit)

    rp = sub.add_parser("replay", help="MCAP log -> Rerun recording (viewer when a display exists)")
    rp.add_argument("log")
    rp.add_argument("--save", metavar="OUT.rrd", help="write the recording here instead of opening the viewer")
    rp.add_argument("--every", type=int, default=None, metavar="N",
                    help="replay every N-th step of the per-step series (1 = every step)")
    rp.add_argument("--rate", type=float, default=None, metavar="HZ",
                    help="replay the per-step series at HZ (first step of each 1/HZ; default 100)")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=cmd_replay)


def add_keygen_parser(sub) -> None:
    """``twin keygen``."""
    kg = sub.add_parser("keygen", help="write an Ed25519 key pair for signing logs (private key mode 0600)")
    kg.add_argument("folder", metavar="DIR", help="folder for twin-signing.key and twin-signing.pub (created if "
                                                  "missing; existing keys are never overwritten)")
    kg.add_argument("--json", action="store_true")
    kg.set_defaults(func=cmd_keygen)
