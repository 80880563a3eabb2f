"""The standing fuzz suites: `python -m pytest tests/fuzz` prints their counts."""
