"""`python -m hevmpc` runs the command line."""

from hevmpc.cli import main

main()
