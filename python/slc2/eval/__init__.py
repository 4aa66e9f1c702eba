"""Evaluation: trajectories (ATE/RPE), meshes (accuracy/completion), loop detection (P/R/F1, recall@K).

The functions behind ``slc2 eval traj|mesh|loops``:

>>> from slc2.data import read_tum
>>> from slc2.eval import evaluate_trajectory, evaluate_mesh, run_loop_benchmark, LoopProtocol
>>> evaluate_trajectory(read_tum("est.txt"), read_tum("gt.txt", allow_invalid=True)).result
>>> evaluate_mesh("rec.ply", "gt.ply").accuracy_cm
>>> run_loop_benchmark("7scenes-redkitchen", ["hsv", "orb-bow"], LoopProtocol())
"""

from .loop_benchmark import run_loop_benchmark
from .loops import LoopMethod, LoopProtocol, evaluate_loops
from .mesh import CullConfig, evaluate_mesh
from .trajectory import evaluate_trajectory, plot_trajectory

__all__ = [
    "CullConfig",
    "LoopMethod",
    "LoopProtocol",
    "evaluate_loops",
    "evaluate_mesh",
    "evaluate_trajectory",
    "plot_trajectory",
    "run_loop_benchmark",
]
