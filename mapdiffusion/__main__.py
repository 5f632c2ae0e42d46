"""``python -m mapdiffusion``: the console script."""

from mapdiffusion.cli import main

main()
