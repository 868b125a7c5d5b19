"""MuJoCo ground-truth simulator of a Verti-4-Wheeler-class robot, and the closed-loop episode runner."""

from vertiplan.sim.episode import EpisodeLogger, EpisodeResult, run_episode
from vertiplan.sim.simulator import OracleDynamics, Simulator

__all__ = ["Simulator", "OracleDynamics", "run_episode", "EpisodeResult", "EpisodeLogger"]
