"""A MAVLink flight's asyncio shell: the connection, the flight sequence, the lockstep gate, the fixed-rate loop,
the link watch, the vehicle's commands, the shutdown and the numba warm-up. Every `await` of a flight lives here;
what they apply is in `offboard.flight.core`.

Import rule: flight imports `offboard.flight.core`, `offboard.controllers`, `mavlink_bridge` and
`sitl_plant.vehicle`; never `offboard.sim`, `offboard.logs` or `offboard.cli` (a recorder is handed in as a
`FlightHook`), and no plant physics.
"""
