"""Frozen copies of code that was optimised, kept as the reference the optimised code is tested and
benchmarked against (same inputs, same seed -> the same results to float32 roundoff).

- ``costs_v0``: vertiplan/costs.py before the shared map query (each term queried the map itself).
- ``grid_v0``: the map queries those terms used (vertiplan/terrain/grid.py, attitude.py).
- ``kinematic_v0``: models/kinematic.py (planar Ackermann + terrain attitude) at the same point.
- ``mppi_v0``: planners/mppi.py (MPPI, MPPIPlanner) at the same point, wired to the three above.

Frozen at commit 67187f5 (main, 2026-12-16). Do not edit except to keep them importable and lint-clean.
"""
