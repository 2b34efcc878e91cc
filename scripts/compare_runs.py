"""Compare two campaign run folders: every MCAP message (topic, log time, bytes), report.json and the campaign's
analysis; keys that one side has and the other lacks are listed (not failures). Usage:
python3 scripts/compare_runs.py OLD_RUN_DIR NEW_RUN_DIR"""
import json
import sys
from pathlib import Path

from mcap.reader import make_reader


def messages(run_dir: Path) -> dict:
    out = {}
    with open(next(run_dir.glob("*.mcap")), "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.data))
    return out


def params(run_dir: Path) -> list[dict]:
    """The /params records as {instance: {name: value}} per message (``twin.log.reader.read_log``)."""
    from twin.log.reader import read_log

    log = read_log(next(run_dir.glob("*.mcap")))
    return [(m.instance, dict(zip(m.names, m.values))) for m in log.topic("/params")[0].messages]


def diff(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'new' if k in b else 'old'}")
            else:
                out += diff(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {str(a)[:80]} != {str(b)[:80]}"]


def main(old: Path, new: Path) -> int:
    ma, mb = messages(old), messages(new)
    bad = 0
    for topic in sorted(set(ma) | set(mb)):
        x, y = ma.get(topic, []), mb.get(topic, [])
        same = x == y
        if not same and topic == "/params":   # new parameters may be added; the old ones must keep their values
            pa, pb = params(old), params(new)
            same = len(pa) == len(pb) and all(ia == ib and all(vb.get(k) == v for k, v in va.items())
                                              for (ia, va), (ib, vb) in zip(pa, pb))
            added = sorted({k for (_, va), (_, vb) in zip(pa, pb) for k in vb if k not in va})
            print(f"{'same' if same else 'DIFF'} /params values of every old parameter; added: {', '.join(added)}")
        print(f"{'same' if same else 'DIFF'} {topic}: {len(x)} / {len(y)} messages")
        bad += not same
    for name in ("report.json", "analysis/analysis.json"):
        pa, pb = old / name, new / name
        if pa.exists() and pb.exists():
            d = diff(json.loads(pa.read_text()), json.loads(pb.read_text()))
            print(f"{name}: {len(d)} differences")
            for line in d[:20]:
                print("   ", line)
            bad += any("only in" not in line for line in d)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
