"""Frozen copies of the code before the shared map query, kept as CODE for one reason:
``benchmarks/mppi_costs.py`` times the old code against the new, interleaved in one process, and a
timing needs the code, not its outputs. The tests no longer import it: they compare the current code
against golden outputs recorded from it (``tests/reference/*.npz``).

- ``costs_v0``: vertiplan/costs.py before the shared map query (each term queried the map itself).
- ``grid_v0``: the map queries those terms used (vertiplan/terrain/grid.py, attitude.py).
- ``kinematic_v0``: models/kinematic.py (planar Ackermann + terrain attitude) at the same point.
- ``mppi_v0``: planners/mppi.py (MPPI, MPPIPlanner) at the same point, wired to the three above.

Frozen at commit 67187f5 (main, 2026-12-16). Do not edit except to keep them importable and lint-clean.
"""
