"""Bezier + particle-swarm motion planner: pure numpy/scipy, no I/O."""
