"""One module per `labvolt` subcommand (see daemon/cli.py)."""
