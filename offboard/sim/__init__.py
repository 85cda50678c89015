"""The in-process closed loop: `simulate` (one batch of N vehicles), its fused numba loop, the sensor models, the
comparison's named test protocols, and an in-process run logged as a rerun recording (record.py).

Import rule: with `offboard.analysis`, the only part of offboard that imports plant physics (`sitl_plant.model`,
disturbances, uncertainty); it imports `offboard.controllers`, `offboard.trajectories` and `offboard.logs`, never
`offboard.flight` or `offboard.cli`.
"""
