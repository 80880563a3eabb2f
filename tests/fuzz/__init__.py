"""The standing fuzz suites (issue 12): `python -m pytest tests/fuzz` prints their counts."""
