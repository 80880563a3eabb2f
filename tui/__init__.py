"""Textual terminal UI, a Zenoh client of the daemon."""
