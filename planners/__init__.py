"""vertiplan.planners: MPPI, pure pursuit, the OMPL global planner and its trackers, and the named
planning pipelines (every one a :class:`vertiplan.Planner`)."""

from vertiplan.planners.global_planner import GlobalPath as GlobalPath
from vertiplan.planners.global_planner import GlobalPlanner as GlobalPlanner
from vertiplan.planners.global_planner import ModelEdgeScorer as ModelEdgeScorer
from vertiplan.planners.global_planner import NoPathError as NoPathError
from vertiplan.planners.mppi import MPPI as MPPI
from vertiplan.planners.mppi import MPPIPlanner as MPPIPlanner
from vertiplan.planners.pipelines import PIPELINES as PIPELINES
from vertiplan.planners.pipelines import PipelineSpec as PipelineSpec
from vertiplan.planners.pipelines import PipelineUnavailable as PipelineUnavailable
from vertiplan.planners.pipelines import check_planner_name as check_planner_name
from vertiplan.planners.pipelines import list_planners as list_planners
from vertiplan.planners.pipelines import make_planner as make_planner
from vertiplan.planners.pipelines import pipeline_spec as pipeline_spec
from vertiplan.planners.pure_pursuit import PurePursuit as PurePursuit
from vertiplan.planning import MPPISettings as MPPISettings
from vertiplan.planning import Planner as Planner
