"""Byte-exact emulator of the Lab-Volt 5250 controller (the fake robot)."""
