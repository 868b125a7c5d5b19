# Map queries and patches (patches engineer); explicit re-exports so no shared __all__ is needed.
from vertiplan.terrain.grid import MapGrid as MapGrid
from vertiplan.terrain.grid import height_at as height_at
from vertiplan.terrain.grid import inside as inside
from vertiplan.terrain.grid import known_at as known_at
from vertiplan.terrain.grid import slope_at as slope_at
from vertiplan.terrain.grid import surface_normal as surface_normal
from vertiplan.terrain.patches import extract_patches as extract_patches
