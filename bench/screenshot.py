"""Headless screenshot of the default blueprint: the check that a recording opens on the paper's figures.

    .venv/bin/python bench/screenshot.py [--rrd FLIGHT.rrd] [--at SECONDS] [--out docs/img/default-blueprint.png]

Without --rrd it first flies the paper's helix in-process (adaptive MRISE, +10 % mass error, a 0.5 N sinusoidal
d_1 from 10 s, 20 s) and logs it with `log_sim_result`. It then starts a headless viewer (no display, no GPU:
Mesa's lavapipe Vulkan driver, Debian package `mesa-vulkan-drivers`), opens the file, waits until the load has
finished and two consecutive frames are identical (the plots fetch their chunks lazily), moves the time cursor
to --at (default: 80 % of the flight, so the flown path and the d_1 arrow show), and saves the PNG.
It fails (exit 1) when a view of the blueprint reports an error or the image is nearly uniform; look at the PNG.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from io import BytesIO
from pathlib import Path

import pyarrow as pa
from PIL import Image
from rerun.chunk import RrdReader
from rerun.experimental import ViewerClient

from offboard.controllers.amrise import AdaptiveMrise
from offboard.controllers.gains import load_gains
from offboard.logs.rrd import rerun_binary
from offboard.sim.record import log_sim_result
from offboard.sim.simulate import simulate
from offboard.trajectories.analytic import Helix
from sitl_plant.disturbances import paper_sinusoid
from sitl_plant.vehicle.params import load_vehicle
from sitl_plant.vehicle.recording import SIM_TIMELINE

ROOT = Path(__file__).resolve().parents[1]
PORT = 9879               # not the viewer's default 9876, so a viewer the user has open is left alone
SETTLE_TIMEOUT_S = 60.0   # lavapipe renders a frame in ~0.3 s; the lazy chunk fetches take a few frames


def fly(path: Path, duration_s: float = 20.0) -> None:
    true = load_vehicle("os4")
    nominal = true.scaled(mass=0.1)
    traj = Helix(centre_enu=(0.0, 0.0, 2.0))
    dist = paper_sinusoid(0.5, t0_s=10.0)
    result = simulate(AdaptiveMrise(nominal, load_gains("amrise")), traj, true_params=true, disturbance=dist,
                      duration_s=duration_s, signals_every=5)
    log_sim_result(result, traj, true, log_path=path, disturbance=dist, nominal=nominal)


def _settled_frame(viewer: ViewerClient) -> bytes:
    """The screenshot once loading is over and two consecutive frames are the same."""
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    last = b""
    while time.monotonic() < deadline:
        if not viewer.get_state().loading:
            frame = viewer.take_screenshot()
            if frame == last:
                return frame
            last = frame
    raise SystemExit(f"screenshot: the viewer did not settle within {SETTLE_TIMEOUT_S:.0f} s")


def screenshot(rrd: Path, out: Path, at_s: float) -> list[str]:
    """Save the PNG; the problems the viewer reported (empty when every view is healthy)."""
    with ViewerClient.spawn(headless=True, port=PORT, hide_welcome_screen=True,
                            executable_path=str(rerun_binary())) as viewer:
        viewer.open(str(rrd))
        viewer.set_time(SIM_TIMELINE, duration=at_s, play_state="paused")
        png = _settled_frame(viewer)
        problems = [f"{view.name}: {report.severity}: {report.summary}"
                    for view in viewer.get_state().views for report in view.reports if report.severity == "error"]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    colours = Image.open(BytesIO(png)).convert("RGB").getcolors(maxcolors=1 << 20)
    if colours is not None and len(colours) < 64:
        problems.append(f"the image has only {len(colours)} colours: an empty layout?")
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rrd", type=Path, help="a recording to show (default: fly and log a 20 s helix)")
    parser.add_argument("--at", type=float, help="time cursor [s of sim_time] (default: 80 %% of the flight)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "default-blueprint.png")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd or Path(tmp) / "helix.rrd"
        if args.rrd is None:
            fly(rrd)
        at_s = args.at if args.at is not None else 0.8 * _duration_s(rrd)
        problems = screenshot(rrd, args.out, at_s)
    for problem in problems:
        print(f"screenshot: {problem}", file=sys.stderr)
    print(f"screenshot: {args.out} at {SIM_TIMELINE} = {at_s:.2f} s")
    return 1 if problems else 0


def _duration_s(rrd: Path) -> float:
    """The last sim_time of the true (or estimated) position in the recording [s]."""
    ends = [chunk.to_record_batch().column(SIM_TIMELINE).cast(pa.int64())[-1].as_py() / 1e9
            for chunk in RrdReader(rrd).stream().to_chunks()
            if chunk.entity_path in ("/plant/position", "/estimate/position") and not chunk.is_static]
    if not ends:
        raise SystemExit(f"screenshot: {rrd} has neither plant/position nor estimate/position")
    return max(ends)


if __name__ == "__main__":
    sys.exit(main())
