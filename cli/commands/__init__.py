"""One module per `labvolt` subcommand (see cli/main.py)."""
