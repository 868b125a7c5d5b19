"""Elevation-map files: the native .npz, plain .npy and grid_map bags.

:mod:`vertiplan.io.maps` loads and saves maps by extension (:func:`load_map`, :func:`save_map`);
:mod:`vertiplan.io.gridmap` converts grid_map_msgs/GridMap messages and reads and writes bags.
"""

from vertiplan.io.errors import MapFormatError
from vertiplan.io.gridmap import (
    BAG_SUFFIXES,
    DEFAULT_TOPIC,
    GRIDMAP_INFO_MSG_ROS1,
    GRIDMAP_INFO_MSG_ROS2,
    GRIDMAP_MSG_ROS1,
    GRIDMAP_MSG_ROS2,
    GRIDMAP_TYPE,
    array_to_gridmap_layer,
    bag_topics,
    gridmap_layer_to_array,
    gridmap_typestore,
    is_gridmap_type,
    write_gridmap_bag,
)
from vertiplan.io.maps import NPZ_FORMAT_VERSION, describe_map, load_map, save_map

__all__ = [
    "BAG_SUFFIXES",
    "DEFAULT_TOPIC",
    "GRIDMAP_INFO_MSG_ROS1",
    "GRIDMAP_INFO_MSG_ROS2",
    "GRIDMAP_MSG_ROS1",
    "GRIDMAP_MSG_ROS2",
    "GRIDMAP_TYPE",
    "MapFormatError",
    "NPZ_FORMAT_VERSION",
    "array_to_gridmap_layer",
    "bag_topics",
    "describe_map",
    "gridmap_layer_to_array",
    "gridmap_typestore",
    "is_gridmap_type",
    "load_map",
    "save_map",
    "write_gridmap_bag",
]
