"""Control laws, their gains and checks, the filters they share, and the metrics that judge them.

    base.py          Estimate / Reference / Command / Trajectory and the Controller protocol every law inherits
    registry.py      `make_controller(name, nominal, gains, **overrides)`: every law we fly by name, shipped or a
                     plugin (MODULE:NAME, an entry point), checked by a trial call; tuning spaces (docs/controllers.md)
    indi.py          INDI (Smeur et al. 2016, Tal and Karaman 2021), built on the public interface only (a baseline)
    amrise.py        adaptive MRISE (the paper's law) and MRISE (lambda frozen)
    se3.py           geometric SE(3) tracking control and SE(3)+I (baselines)
    px4_cascade.py   PX4's position / attitude / rate cascade (a baseline)
    rate_path.py     the vehicle's rate loop as a lag, for rates mode's lead
    gains.py, gains/ (adaptive) MRISE gain files, validated; gain_io.py: the baselines' gain files
    gain_checks.py   the paper's Condition 2 and the loop margins
    filters.py       command filter and dirty derivative (numba), shared by controllers and sensor models
    metrics.py       `TrackingMetrics`: the tracking metrics of every harness (simulate, the app, the scenarios)

Import rule: controllers import nothing of offboard outside this package (trajectories excepted) and of the plant
only `sitl_plant.vehicle` (parameters, rotations, the mixer, PX4's loops): a law is flown the same way in a MAVLink
flight and in the in-process loop.
"""
