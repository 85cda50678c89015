"""`python -m offboard.cli` is the `offboard` command."""
from offboard.cli.main import run

run()
