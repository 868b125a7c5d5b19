"""vertiplan.planners: MPPI, trackers and the named planning pipelines."""

from vertiplan.planners.mppi import MPPI as MPPI
from vertiplan.planners.mppi import MPPIPlanner as MPPIPlanner
from vertiplan.planners.pipelines import list_planners as list_planners
from vertiplan.planners.pipelines import make_planner as make_planner
