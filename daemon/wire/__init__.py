"""The daemon's wire contract and a typed client of it (docs/api.md): what a program needs to
talk to a labvolt daemon over Zenoh, with no dependency on the daemon's own internals."""
