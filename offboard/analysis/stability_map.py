"""The stability map of the full linearised loop over (alpha2, motor lag tau_m), for the paper's gains and ours.

`python -m offboard.analysis.stability_map [--out docs/img/stability_map.png]` linearises the hover loop
(`offboard.analysis.linearise`) on a grid and draws the largest real part of its continuous poles, in two
regimes of the tanh terms: at their small-signal slope (lambda-hat at lambda_0: kappa lambda adds to the loop
gain, valid while |eta| < 1 / kappa) and saturated (lambda = alpha_F = alpha_tau = 0: the linear part alone,
what is left once |eta| leaves the boundary layer, as on the helix from t = 0). Needs matplotlib (the `plots`
or `test` extra).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from offboard.analysis.linearise import HoverLoop, linearise, with_motor_lag
from offboard.controllers.gains import AmriseGains, load_gains
from sitl_plant.vehicle.params import VehicleParams, load_vehicle

ALPHA2 = np.linspace(0.0, 100.0, 26)
TAU_M_S = np.linspace(0.004, 0.040, 19)
REGIMES = {"tanh at small signal (lambda_hat(0))": {},
           "tanh saturated (linear part only)": dict(lambda1_0=0.0, lambda2_0=0.0, alpha_f=0.0, alpha_tau=0.0)}
GAIN_SETS = {"paper's gains (amrise_paper)": "amrise_paper", "ours (amrise)": "amrise"}


def max_real_grid(gains: AmriseGains, nominal: VehicleParams, alpha2=ALPHA2, tau_m_s=TAU_M_S) -> np.ndarray:
    """(len(alpha2), len(tau_m_s)) largest real part of the continuous poles [1/s]; > 0 unstable."""
    true = [with_motor_lag(nominal, tau) for tau in tau_m_s]
    out = np.empty((len(alpha2), len(tau_m_s)))
    for i, a2 in enumerate(alpha2):
        g = gains.with_overrides(alpha2=float(a2), lambda1_max=np.inf, lambda2_max=np.inf)
        out[i] = [lin.slowest.real for lin in linearise(HoverLoop(g, nominal), true)]
    return out


def draw(out: Path, nominal: VehicleParams) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True, sharey=True, constrained_layout=True)
    for col, (label, name) in enumerate(GAIN_SETS.items()):
        base = load_gains(name)
        for row, (regime, over) in enumerate(REGIMES.items()):
            ax = axes[row, col]
            grid = max_real_grid(base.with_overrides(**over), nominal)
            mesh = ax.pcolormesh(TAU_M_S * 1e3, ALPHA2, np.clip(grid, -5, 5), cmap="RdBu_r", vmin=-5, vmax=5,
                                 shading="nearest")
            ax.contour(TAU_M_S * 1e3, ALPHA2, grid, levels=[0.0], colors="k", linewidths=1.5)
            ax.plot(nominal.motor_time_constant_s * 1e3, base.alpha2, "k*", markersize=14,
                    label=f"{name}: alpha2 = {base.alpha2:g}, tau_m = {nominal.motor_time_constant_s * 1e3:g} ms")
            ax.set_title(f"{label}, {regime}", fontsize=9)
            ax.legend(loc="upper right", fontsize=8)
            if row == 1:
                ax.set_xlabel("motor time constant tau_m [ms]")
            if col == 0:
                ax.set_ylabel("alpha2 [1/s]")
    fig.colorbar(mesh, ax=axes, label="largest real part of the closed-loop poles [1/s] (clipped to +-5; "
                                      "black: 0)")
    fig.suptitle(f"Full loop linearised about hover ({nominal.name}, 500 Hz control, 5 ms gyro derivative filter, "
                 "40 rad/s command filter): red is unstable", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m offboard.analysis.stability_map", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/img/stability_map.png"))
    p.add_argument("--vehicle", default="os4")
    args = p.parse_args(argv)
    draw(args.out, load_vehicle(args.vehicle))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
