"""``python -m terrainflight`` runs the command line."""

from terrainflight.app.cli import main

main()
