"""vertiplan.planners: MPPI, trackers and the named planning pipelines."""
