#!/usr/bin/env python3
"""Regenerate docs/replay.png: the default replay of a default campaign, rendered by the real Rerun viewer
headless (Xvfb + Mesa's software Vulkan driver; `scripts/install.sh` installs them when apt is usable).

    python3 scripts/replay_screenshot.py                 # runs `twin campaign` into a temporary folder first
    python3 scripts/replay_screenshot.py --log RUN.mcap  # or use an existing campaign log
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log", help="a campaign's .mcap (default: run the default campaign first)")
    p.add_argument("--out", default=str(ROOT / "docs" / "replay.png"))
    p.add_argument("--size", default="1600x1000", help="viewer window in logical points (default 1600x1000)")
    p.add_argument("--width", type=int, default=1400, help="width of the saved PNG in pixels (default 1400)")
    args = p.parse_args()

    from twin.runner.logtools.replay_scene import replay, screenshot, viewer_unavailable

    reason = viewer_unavailable()
    if reason:
        print(f"replay_screenshot: {reason}", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log = Path(args.log) if args.log else None
        if log is None:
            subprocess.run([sys.executable, "-m", "twin.cli", "campaign", "--out", str(tmp)], check=True, cwd=ROOT)
            log = next(tmp.glob("*/*.mcap"))
        rrd = tmp / "replay.rrd"
        replay(log, rrd)
        raw = screenshot(rrd, tmp / "raw.png", size=args.size)
        from PIL import Image

        img = Image.open(raw).convert("RGB")
        img = img.resize((args.width, round(img.height * args.width / img.width)), Image.LANCZOS)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        part = out.with_name(out.name + ".part.png")
        img.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(part, optimize=True)
        part.replace(out)
    print(f"wrote {out} ({out.stat().st_size // 1024} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
