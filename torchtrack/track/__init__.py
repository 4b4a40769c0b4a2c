"""Tracking stage: geodesic extrema, pose features, the per-actor pose database (faiss index)."""

from .database import (DB_FORMAT_VERSION, PoseDatabase, PoseLookup, PoseSet, candidate_poses, ground_height,
                       library_poses, mirror_poses, rest_checksum, sample_poses, thin_poses)
from .features import (EFFECTOR_LABELS, FEATURE_VERSION, FeatureSet, camera_yaw, effector_points,
                       feature_vertex_ids, features_from_points, place_poses, posed_effectors,
                       side_swap_permutations)
from .geodesic import ExtremaLabels, GeodesicExtrema, geodesic_extrema, label_by_reference, label_extrema
from .index import FeatureIndex, Neighbours

__all__ = ["DB_FORMAT_VERSION", "PoseDatabase", "PoseLookup", "PoseSet", "candidate_poses", "ground_height",
           "library_poses", "mirror_poses", "rest_checksum", "sample_poses", "thin_poses",
           "EFFECTOR_LABELS", "FEATURE_VERSION", "FeatureSet", "camera_yaw", "effector_points",
           "feature_vertex_ids", "features_from_points", "place_poses", "posed_effectors",
           "side_swap_permutations", "ExtremaLabels", "GeodesicExtrema", "geodesic_extrema",
           "label_by_reference", "label_extrema", "FeatureIndex", "Neighbours"]

# The tracker (issue 7): appended by the tracker's author.
from .baseline import BaselineBatchTracker, BaselineTracker  # noqa: E402
from .builders import create_tracker  # noqa: E402
from .tracker_core import BatchTracker, Tracker  # noqa: E402
from .tracker_records import StageTimings, TrackerConfig, TrackResult  # noqa: E402

__all__ += ["BaselineBatchTracker", "BaselineTracker", "BatchTracker", "StageTimings", "Tracker", "TrackerConfig",
            "TrackResult", "create_tracker"]
