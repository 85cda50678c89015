"""The `offboard` command (main.py), `offboard fly` and the flight options (fly.py), `offboard demo` with its plant
subprocess (demo.py), and child processes that die with their parent (children.py).

Import rule: cli composes. It is the one package that joins a flight (`offboard.flight`) with a recorder or a ULog
writer (`offboard.logs`) or the in-process simulation (`offboard.sim`); nothing in offboard imports cli, and the
`scenarios` package only through `offboard.cli.children`.
"""
