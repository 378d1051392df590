"""``python -m hilobc``: the command line."""

from hilobc.cli import main

main()
