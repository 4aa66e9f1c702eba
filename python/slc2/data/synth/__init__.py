"""The built-in synthetic world: furnished rooms with semantics, a looping camera path, and a Replica-layout
writer (``synthesize``; CLI ``slc2 synth``)."""

from .path import camera_path, motion_stats
from .render import PRESETS, Renderer, SensorNoise
from .scene import CLASS_NAMES, Scene, SceneLayout, build_scene
from .writer import SynthConfig, read_ply, synthesize, write_ply

__all__ = [
    "CLASS_NAMES", "PRESETS", "Renderer", "Scene", "SceneLayout", "SensorNoise", "SynthConfig", "build_scene",
    "camera_path", "motion_stats", "read_ply", "synthesize", "write_ply",
]
