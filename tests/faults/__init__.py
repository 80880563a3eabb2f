"""The standing fault campaign (issue 12): `python -m pytest tests/faults` prints its table."""
