"""The personalised real-time tracker: the public names in one place.

The tracker itself (stages, state, batching) is :mod:`.tracker_core`; its records are
:mod:`.tracker_records`; the Baak-style baseline is :mod:`.baseline`; trackers by name
(:func:`create_tracker`) and the benchmark factories are :mod:`.builders`.
"""

from .builders import TRACKER_KINDS, create_tracker
from .tracker_core import BatchTracker, Tracker
from .tracker_records import MODES, StageTimings, StreamState, TrackerConfig, TrackResult

__all__ = ["MODES", "TRACKER_KINDS", "BatchTracker", "StageTimings", "StreamState", "TrackResult", "Tracker",
           "TrackerConfig", "create_tracker"]
