"""Terrain: generators, map queries (height, normal, slope, inside, known), patches, chassis attitude."""

from vertiplan.terrain.attitude import attitude_from_heights as attitude_from_heights
from vertiplan.terrain.attitude import rest_height_of as rest_height_of
from vertiplan.terrain.attitude import terrain_attitude as terrain_attitude
from vertiplan.terrain.generators import GENERATORS as GENERATORS
from vertiplan.terrain.generators import add_sensor_artifacts as add_sensor_artifacts
from vertiplan.terrain.generators import generate as generate
from vertiplan.terrain.grid import MapGrid as MapGrid
from vertiplan.terrain.grid import height_at as height_at
from vertiplan.terrain.grid import inside as inside
from vertiplan.terrain.grid import known_at as known_at
from vertiplan.terrain.grid import slope_at as slope_at
from vertiplan.terrain.grid import surface_normal as surface_normal
from vertiplan.terrain.patches import extract_patches as extract_patches
