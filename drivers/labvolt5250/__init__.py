"""Lab-Volt 5250 controller: arm model, sans-I/O protocol, serial link, session."""
