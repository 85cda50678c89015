"""Minimal reproduction: `rerun FILE --headless --screenshot-to PNG` fails on a small, valid recording whose blueprint
shows enough views at once (issue 18 item 6; docs/recording.md "Check: a headless screenshot").

    .venv/bin/python bench/headless_cli_repro.py [--out DIR] [--tries 3]

It writes, with the rerun SDK alone (no project recorder, no merge, one recording, 100 rows), the same data under
three blueprints: the project's Fig. 1 container alone, one plain time-series view alone, and the two side by side.
`rerun rrd verify` accepts all three. Then it runs the viewer's own headless screenshot on each, --tries times, and
counts the pictures that show the recording rather than the viewer's "Data source finished without loading a
recording" page (told apart by the open recording's highlight in the left panel, which the failure page lacks).
The same file loads in one try and not in the next: a race in the viewer's headless path, more likely the more
views the blueprint shows at once; look at the PNGs in --out too.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from offboard.logs.blueprint import figure_1  # noqa: E402
from offboard.logs.rrd import rerun_binary

SELECTED_RGB = np.array([38, 115, 230])      # the left panel's highlight of the open recording (rerun 0.41 theme)


def write(path: Path, blueprint: rrb.Blueprint) -> None:
    rec = rr.RecordingStream("mrise-offboard")
    rec.save(str(path), default_blueprint=blueprint)
    for i in range(100):
        rec.set_time("sim_time", duration=i * 0.01)
        rec.log("/plant/position", rr.Scalars([i * 0.1, 0.0, 1.0]))
        rec.log("/world/p", rr.Points3D([[i * 0.1, 0.0, 1.0]]))
    rec.flush()


def shows_recording(png: Path) -> bool:
    px = np.asarray(Image.open(png).convert("RGB"), dtype=int)
    left = px[:, : px.shape[1] // 5]
    return bool((np.abs(left - SELECTED_RGB).sum(axis=2) < 60).sum() > 200)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/headless-repro"))
    ap.add_argument("--tries", type=int, default=3)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    series = rrb.TimeSeriesView(name="p", contents=["/plant/position"])
    cases = {"fig1-alone": rrb.Blueprint(figure_1(), auto_views=False),
             "series-alone": rrb.Blueprint(series, auto_views=False),
             "fig1-and-series": rrb.Blueprint(rrb.Horizontal(figure_1(), series), auto_views=False)}
    rerun = rerun_binary()
    for name, bp in cases.items():
        rrd = args.out / f"{name}.rrd"
        write(rrd, bp)
        ok = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
        shown = 0
        for k in range(args.tries):
            png = args.out / f"{name}-{k}.png"
            subprocess.run([rerun, "--headless", "--bind", "127.0.0.1", "--window-size", "800x600",
                            "--screenshot-to", str(png), str(rrd)], capture_output=True, timeout=120)
            shown += png.exists() and shows_recording(png)
        print(f"{name:16s} rrd verify {'ok' if ok else 'FAILED'}; headless screenshot showed the recording in "
              f"{shown} of {args.tries} tries")
    return 0


if __name__ == "__main__":
    sys.exit(main())
