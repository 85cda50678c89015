"""The offboard app, its control laws and the in-process closed loop (docs/architecture.md, "offboard").

Each sub-package has one role, named by its folder; its `__init__.py` says the role and the import rule, and
re-exports nothing (tests/test_import_rule.py holds every rule):

    cli/           the `offboard` command: the one place that joins a flight with a recorder, a ULog or the sim
    flight/        a MAVLink flight's asyncio shell (every await of a flight); flight/core/: the flight without I/O
    controllers/   control laws, their gains and checks, the filters they share, the metrics that judge them
    sim/           the in-process closed loop (with analysis/, the only part of offboard importing plant physics)
    logs/          recordings and logs: rerun, .rrd files, the viewer layout, ULog in and out
    analysis/      the closed loop linearised and mapped, on the real step functions
    trajectories/  the trajectory library
"""
