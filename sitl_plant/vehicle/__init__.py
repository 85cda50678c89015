"""What the plant and the offboard flight both know about the vehicle: parameter sets (params, the .toml files
here), the TOML reader, rotations, the mixer, PX4's on-board control kernels, the recording's names and plan, and
numba's side: the decorator of every kernel of ours with its cache stamp (jit_cache), the compile progress (jit).

The one import rule (docs/architecture.md, "Import rules"; tests/test_import_rule.py holds it): the flight path
(`offboard --udp` against PX4 or our plant) imports this sub-package of `sitl_plant` and nothing else of it,
and nothing in here imports the rest of `sitl_plant`. No module here opens a socket, starts a thread or a
process, or reads the plant's physics (the recording modules write a file only when their caller opens a stream).
"""
