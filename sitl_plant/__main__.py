"""`python -m sitl_plant` runs the `sitl-plant` command."""
import sys

from sitl_plant.cli import main

sys.exit(main())
