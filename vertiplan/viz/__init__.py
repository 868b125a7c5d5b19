"""Rerun visualisation of planning: the map, the robot, sampled rollouts, the plan, goal and metrics.

    import vertiplan as vp
    from vertiplan.viz import RerunLogger
    with RerunLogger("episode.rrd", map=m) as log:           # headless: writes an .rrd
        vp.sim.run_episode(sim, planner, goal, logger=log)
    # open it with `rerun episode.rrd` (the viewer ships with rerun-sdk)

Entity layout (all in the world frame, metres):

- ``world/map``            Mesh3D of the elevation map (static), coloured by height, NaN cells left out;
- ``world/robot``          Transform3D of the current pose, with static children ``world/robot/body``
                           (Boxes3D, the chassis), ``world/robot/wheels`` (Cylinders3D) and
                           ``world/robot/axes`` (Arrows3D, body x/y/z);
- ``world/rollouts``       LineStrips3D of the sampled rollouts (lowest cost first), coloured by cost
                           (green = cheap, red = expensive, dark grey = infeasible);
- ``world/plan``           LineStrips3D of the chosen trajectory (current pose + predicted poses), thick
                           magenta, drawn over the rollouts;
- ``world/goal``           Points3D at the goal (radius = the goal tolerance);
- ``world/path``           LineStrips3D of the driven path, a trail that grows every step;
- ``world/global_path``    LineStrips3D of the global path being followed (``Plan.info.global_path``);
- ``world/recorded_path``  LineStrips3D of a recorded run's whole path (bag replay only, static);
- ``legend``               TextDocument: what each colour means (cost ramp, plan, trail, robot axes);
- ``world/target``         Points3D of the point the planner steers at (``Plan.info.target``: a
                           tracker's carrot, pure pursuit's look-ahead point);
- ``world/traversability`` Points3D (static) of a traversability map's cells, 2 cm above the terrain,
                           coloured by the cheapest heading's cost (hard cells red), when the logger is
                           given ``traversability=``;
- ``metrics/cost/<term>``  Scalars: per-term cost of the chosen plan (``Plan.info.costs``),
                           ``metrics/cost/total`` its total;
- ``metrics/ess``, ``metrics/plan_ms``, ``metrics/roll_deg``, ``metrics/pitch_deg``: Scalars;
- ``log``                  TextLog of planner warnings (infeasible, fallback) and the episode result.

Everything is on the ``sim_time`` timeline (a duration, seconds: ``State.time``) and a ``step``
sequence (a bag replay adds ``ros_time``, the recording's own clock, and logs ``world/map`` on the
timeline, one mesh per received map).

Default view (:func:`default_blueprint`): the 3D eye sits high and oblique, looking down at the box
that holds the map and the robot's route (start to goal), so the robot, the rollouts and the plan are
in sight on opening (``follow=True``: the eye tracks the robot instead); on the right the legend, the
total plan cost, one small plot per cost term (each on its own scale), ESS, plan time, |roll|/|pitch|
and the text log. A file opens on the planner at work: the viewer plays from step 0 into
:data:`OPENING_STEPS` steps mid-run that logged rollouts and loops over them (the time panel's
selection; rerun's blueprint holds no time cursor). :class:`RerunLogger` writes this layout into the
file on close (framed on its first step's route, with its cost terms), and sends it to a live viewer
at the first step. Each :class:`RerunLogger` owns an explicit ``rr.RecordingStream`` (never the
global one), so loggers in tests or parallel runs do not interfere. Wall-clock ``log_time`` is
switched off, so two runs with the same seed write the same data (up to rerun's row ids).

Size: the map mesh is downsampled (block mean over NaN-aware blocks) to at most ``max_map_vertices``
vertices and only the ``top_n`` lowest-cost rollouts are logged per step (``top_n=None``: all that the
plan carries; build the planner with ``return_rollouts=True, n_rollouts=K`` to get all K samples).

Modules, one job each (every name is importable from ``vertiplan.viz`` too): :mod:`.colors` (the
palette), :mod:`.scene` (terrain mesh, robot, goal, paths, layers), :mod:`.plans` (rollouts, the plan,
metrics), :mod:`.layout` (the blueprint), :mod:`.recording` (streams and .rrd paths), :mod:`.logger`
(:class:`RerunLogger`).
"""

from vertiplan.viz.colors import PLAN_RGBA, RECORDED_RGBA, TRAIL_RGBA, cost_colors, height_colors
from vertiplan.viz.layout import LEGEND_MD, OPENING_STEPS, camera_eye, default_blueprint, opening_steps
from vertiplan.viz.logger import RerunLogger
from vertiplan.viz.plans import log_metrics, log_plan, log_rollouts
from vertiplan.viz.recording import check_rrd_path, new_recording
from vertiplan.viz.scene import (
    log_global_path,
    log_goal,
    log_map,
    log_path,
    log_pose,
    log_robot,
    log_target,
    log_traversability,
    map_mesh_arrays,
    mesh_normals,
)

__all__ = [
    "RerunLogger",
    "new_recording",
    "default_blueprint",
    "map_mesh_arrays",
    "mesh_normals",
    "log_map",
    "log_robot",
    "log_pose",
    "log_global_path",
    "log_target",
    "log_traversability",
    "log_goal",
    "log_rollouts",
    "log_plan",
    "log_metrics",
    "log_path",
    "cost_colors",
    "height_colors",
    "check_rrd_path",
    "camera_eye",
    "LEGEND_MD",
    "OPENING_STEPS",
    "opening_steps",
    "PLAN_RGBA",
    "TRAIL_RGBA",
    "RECORDED_RGBA",
]
