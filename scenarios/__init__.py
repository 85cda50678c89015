"""Declarative scenario files and their runners (issue 8; docs/scenarios.md, docs/paper-comparison.md).

schema (the file format, validated on load), runner (MAVLink runs: flight process + sitl-plant + a listening
ground station), flight (the flight process), criteria, sweep (the paper's comparison, in-process batches),
report and files (outputs), cli (the `scenarios` command). This package sits on top: it imports offboard and
sitl_plant, nothing imports it.
"""
