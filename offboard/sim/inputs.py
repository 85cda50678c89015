"""What an in-process run is flown against, from command-line specs: the true vehicles and the disturbance.

Here rather than in `offboard.cli` because both draw on plant physics (`sitl_plant.uncertainty`,
`sitl_plant.disturbances`), which only `offboard.sim` and `offboard.analysis` import.
"""
from __future__ import annotations

from offboard.controllers.metrics import MetricsError as SimulationError
from sitl_plant import disturbances
from sitl_plant.disturbances import Disturbance
from sitl_plant.uncertainty import sample_uncertainty
from sitl_plant.vehicle.params import VehicleParams


def disturbance_from_spec(spec: str, protocol=None, offset_s: float = 0.0) -> Disturbance | None:
    """none | paper[:AMPLITUDE_N[:T0_S]]: the paper's d_1 = A [sin t, cos t, sin t] N from t0 (0.5 N, 15 s); with
    a protocol (offboard.sim.protocol.Protocol) t0 counts from the end of the take-off (`offset_s`) and the onset
    is the protocol's (step or ramp)."""
    kind, *rest = spec.split(":")
    if kind == "none" and not rest:
        return None
    if kind == "paper" and len(rest) <= 2:
        try:
            values = [float(v) for v in rest]
        except ValueError:
            raise SimulationError(f"--disturbance: expected paper[:AMPLITUDE_N[:T0_S]], got {spec!r}") from None
        if protocol is not None:
            amplitude, t0 = (values + [0.5, 15.0][len(values):])[:2]
            return protocol.paper_disturbance(amplitude, t0, offset_s)
        return disturbances.paper_sinusoid(*values)
    raise SimulationError(f"--disturbance: expected none or paper[:AMPLITUDE_N[:T0_S]], got {spec!r}")


def true_vehicles(nominal: VehicleParams, uncertainty: float, n: int,
                  seed: int) -> VehicleParams | list[VehicleParams]:
    """The nominal vehicle (uncertainty 0), else `n` seeded draws of nominal x (1 + delta), |delta| <= uncertainty."""
    if uncertainty < 0 or uncertainty >= 1:
        raise SimulationError(f"--uncertainty: expected a fraction in [0, 1), got {uncertainty}")
    return sample_uncertainty(nominal, uncertainty, n, seed)[0] if uncertainty else nominal
