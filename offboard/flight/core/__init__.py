"""The flight without I/O: its types and exit codes, the control step, the estimator and the telemetry intake,
setpoint encoding, the sequence and the supervisor as pure rules, the divergence guard, the outcome judge, the
take-off, the summary. Each is driven by its inputs alone: no await, socket or clock.

Import rule: core imports no asyncio, socket or time, and nothing of `offboard.flight` outside core; of the rest of
offboard only `offboard.controllers` and `offboard.trajectories`; of the plant only `sitl_plant.vehicle`.
"""
