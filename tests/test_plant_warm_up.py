"""The plant compiles or loads every numba kernel before its first HEARTBEAT (`sitl_plant.warm_up`), with the
argument types the real paths use: flying every setpoint kind, the auto modes, all telemetry and a non-finite
reset afterwards adds no kernel specialisation (a new one would be compiled under the client's first setpoint,
about 25 s on a fresh checkout). Run in a fresh interpreter, so that no other test has compiled anything yet."""
from __future__ import annotations

import json
import subprocess
import sys

from plant_harness import REPO, free_udp_ports

SCRIPT = r"""
import asyncio, dataclasses, json, sys
import numba
import numpy as np
from pymavlink.dialects.v20 import common as M
from mavlink_bridge.px4 import Px4Mode
from sitl_plant import disturbances, model, onboard, sensors, server, setpoints
from sitl_plant.vehicle import mixer, px4_control, rotations
from sitl_plant.config import MavlinkConfig, PlantConfig

MODULES = (disturbances, mixer, model, onboard, px4_control, rotations, sensors)

def specialisations():
    return {f"{m.__name__.rsplit('.', 1)[-1]}.{n}": len(d.signatures) for m in MODULES for n, d in vars(m).items()
            if isinstance(d, numba.core.registry.CPUDispatcher)}

async def main(port, remote):
    config = dataclasses.replace(PlantConfig(), mavlink=MavlinkConfig(offboard_port=port,
                                                                      offboard_remote_port=remote, gcs=False))
    s = server.PlantServer(config)
    await s.open()
    before = specialisations()
    c = s.commander
    c.armed, c.mode, c.landed = True, Px4Mode.OFFBOARD, False
    q = s.plant.x[0, 6:10]
    msgs = [setpoints.attitude_target(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0.1, 0.2,
                                                                            0.3, 0.8)),
            setpoints.attitude_target(M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [0.9, 0.1, 0, 0.1], 0, 0, 0,
                                                                            0.8)),
            setpoints.position_target(M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0), q),
            setpoints.position_target(M.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, M.MAV_FRAME_BODY_NED, 0x9C7, 0, 0, 0, 1.0, 0.5, -0.5, 0, 0, 0, 0.5, 0), q),
            setpoints.actuator_target(M.MAVLink_set_actuator_control_target_message(
                0, 0, 1, 1, [0.1, -0.1, 0.05, 0.8, 0, 0, 0, 0]))]
    for sp in msgs:
        s.core.offboard_sp = sp
        s.core.advance(40)
        for ls in s.links:
            s._send_set(ls, list(ls.streams.period_s), force=())
    for mode in (Px4Mode.AUTO_TAKEOFF, Px4Mode.AUTO_LOITER, Px4Mode.AUTO_LAND):
        c.mode = mode
        s.core.advance(40)
    s.plant.x[0, 3] = np.nan
    s.core.advance(4)
    s.plant.wrench()
    s.close()
    print(json.dumps({"before": before, "after": specialisations(), "non_finite": s.core.non_finite_states}))

asyncio.run(main(int(sys.argv[1]), int(sys.argv[2])))
"""


def test_every_kernel_is_ready_before_the_first_heartbeat():
    port, remote = free_udp_ports(2)
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(port), str(remote)], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    before, after = out["before"], out["after"]
    assert out["non_finite"] == 1
    for name in ("model.step_kernel", "model.outputs_kernel", "onboard._control", "sensors._imu_vectors",
                 "rotations.euler_from_quat", "rotations.quat_to_rotmat"):
        assert before[name] >= 1, name
    assert {k: v for k, v in after.items() if v != before[k]} == {}
