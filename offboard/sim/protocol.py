"""The test protocols of the in-process comparison: what a flight of `offboard.sim.simulate` assumes about sensors,
delay, the start and the disturbance's onset. Each is named wherever a result is shown.

- "idealised" (the paper's and, until issue 15, the project's): perfect state, no sensor noise, no delay, every
  vehicle starting on its flat state at t = 0, the disturbance switched on as a jump at t0;
- "realistic": PX4 SITL's default IMU noise and residual-bias walk (`offboard.sim.sensors.PX4_SITL_IMU`, with its
  source), one control period of delay, take-off from the ground to the trajectory (`WithTakeoff`, windows and
  the disturbance's t0 counted from the end of the take-off), the disturbance switched on as the paper's jump;
- "realistic_ramp": the same with the disturbance ramped on over 2 s (smootherstep envelope: the paper's
  Assumption 2 bounds the disturbance's derivative, which a jump violates).

Position, velocity and attitude stay the plant's true state in every protocol (an ideal estimator).
"""
from __future__ import annotations

from dataclasses import dataclass

from offboard.sim.sensors import PX4_SITL_IMU, SensorConfig

ONSETS = ("step", "ramp")


class ProtocolError(ValueError):
    """Unknown protocol name (one line)."""


@dataclass(frozen=True)
class Protocol:
    name: str
    sensors: SensorConfig
    start: str                 # offboard.sim.simulate start: "on_trajectory" | "ground"
    onset: str                 # "step": the disturbance jumps on at t0; "ramp": ramped on over ramp_s
    ramp_s: float = 0.0        # [s]
    description: str = ""

    def offset_s(self, trajectory) -> float:
        """Trajectory time 0 in simulate's time: after the take-off when starting on the ground."""
        if self.start != "ground":
            return 0.0
        from offboard.trajectories.segments import WithTakeoff
        return WithTakeoff(trajectory).takeoff_duration_s

    def paper_disturbance(self, amplitude_n: float, t0_s: float, offset_s: float = 0.0):
        """The paper's d_1 = A [sin t, cos t, sin t] N from trajectory time t0_s, with this protocol's onset.

        Note: the sinusoid is in absolute (simulate) time, so with a take-off offset its phase at onset differs
        from the idealised protocol's; the amplitude and the onset time in trajectory time are the same."""
        from sitl_plant.disturbances import paper_sinusoid
        return paper_sinusoid(amplitude_n, t0_s + offset_s, self.ramp_s if self.onset == "ramp" else 0.0)


PROTOCOLS: dict[str, Protocol] = {
    "idealised": Protocol("idealised", SensorConfig(), "on_trajectory", "step",
                          description="perfect state, no noise or delay, start on the trajectory, step onset"),
    "realistic": Protocol("realistic", SensorConfig(**PX4_SITL_IMU, delay_steps=1), "ground", "step",
                          description="PX4 SITL IMU noise and bias walk, one control period of delay, take-off "
                                      "from the ground, step onset"),
    "realistic_ramp": Protocol("realistic_ramp", SensorConfig(**PX4_SITL_IMU, delay_steps=1), "ground", "ramp",
                               ramp_s=2.0, description="as realistic, the disturbance ramped on over 2 s"),
}


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise ProtocolError(f"protocol: unknown {name!r} (known: {', '.join(PROTOCOLS)})")
    return PROTOCOLS[name]
