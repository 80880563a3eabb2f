"""The standing fault campaign: `python -m pytest tests/faults` prints its table."""
