"""``python -m terrainflight`` runs the command line."""

from terrainflight.cli import main

main()
