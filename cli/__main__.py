# PYTHON_ARGCOMPLETE_OK  (argcomplete's marker, as in cli/main.py)
"""`python -m cli`: the `labvolt` command run by an interpreter, without its console script."""

import sys

from cli.main import main

sys.exit(main())
