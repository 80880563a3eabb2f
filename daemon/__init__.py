"""The labvolt daemon: supervisor, executor, Zenoh API, journal, command line."""
