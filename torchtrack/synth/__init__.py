"""Synthesis: procedural motions, BVH mocap import/export, actors, rendered benchmark datasets.

Modules: :mod:`.motions` (Motion, generate_motion, motion_library, grounding),
:mod:`.primitives` (the documented motion primitives of classes D1-D4), :mod:`.bvh`
(read/write BVH), :mod:`.retarget` (BVH onto the 31 DoF), :mod:`.actors` (benchmark and
random bodies), :mod:`.dataset` (render calibration pairs and sequences with ground truth).
"""

from .motions import (
    MOTION_CLASSES,
    Motion,
    generate_motion,
    ground_poses,
    lift_of,
    motion_library,
    take_seed,
)

__all__ = ["MOTION_CLASSES", "Motion", "generate_motion", "ground_poses", "lift_of", "motion_library", "take_seed"]
