"""Settings of :func:`~.shape_fit.fit_shape`: the multiscale ICP levels and :class:`FitConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..sensor.segment import SegmentConfig
from .solver import SolverSettings

__all__ = ["Level", "FitConfig", "DEFAULT_LEVELS"]


@dataclass(frozen=True)
class Level:
    """One multiscale level: pairs drawn per frame and direction (None = all), ICP rounds,
    LM iterations per round, the largest pair distance kept (metres) and, optionally, the
    robust cost's delta for this level, the number of leading shape components
    optimised at this level (None: the solver's delta, all components), and the
    adaptive pair rejection factor (pairs beyond trim x the median distance; None: off),
    the mesh -> cloud weight at this level (None: ``FitConfig.mesh_weight``) and the
    point-to-plane / point-to-point switch distance tau of Eq. 4 (None: the solver's)."""

    num_mesh: int | None
    num_cloud: int | None
    rounds: int
    iterations: int
    max_distance: float
    delta: float | None = None
    components: int | None = None
    trim: float | None = None
    mesh_weight: float | None = None
    tau: float | None = None


# Coarse to fine: few pairs, wide robust cost and shape-plus-pose moves first; then more
# pairs with adaptive outlier rejection; the last level uses every cloud point and the
# cloud -> mesh term only: with a discretely sampled cloud, the mesh -> cloud pairs are
# biased at silhouettes and sharp features (0.4 mm mean at the true body), enough to
# move weakly observed shape components by 0.1-0.3 standard deviations (tests).
# The first level keeps pairs up to 5 cm apart point-to-plane (the paper's 15 mm from the
# second on): closest-point ICP converges linearly, slowest where point-to-point pairs pin
# the mesh to the current closest points, and with Kinect v1 noise at 2.6 m (sigma about
# 1 cm) many pairs are beyond 15 mm. From the mean body the slowest direction is the body
# height against the root height (the mesh must slide along the vertical surfaces of legs
# and torso); with the feet cut off by the image border nothing below anchors the slide,
# and a 1.91 m person stopped 3 cm high and 6 cm short within the budget at 15 mm
# (bench_shape feet_cut without the floor prior: 12.8 mm, now 4.0 mm; noise-free data
# converged either way). The full views gain too (two views 4.70 -> 4.45 mm).
DEFAULT_LEVELS = (Level(300, 600, 8, 3, 0.30, 0.1, tau=0.05), Level(1000, 2500, 4, 3, 0.10, trim=4.0),
                  Level(None, None, 2, 3, 0.05, trim=4.0, mesh_weight=0.0))


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_shape` (metres unless named otherwise)."""

    num_components: int = 13
    threads: int | None = 1  # torch CPU threads for the fit (None: leave torch's setting); see runtime
    levels: tuple[Level, ...] = DEFAULT_LEVELS
    solver: SolverSettings = field(default_factory=SolverSettings)
    visibility_tol: float = 0.01
    facing: bool = True
    min_facing_cos: float = 0.0
    visibility_max_width: int | None = None
    min_points: int = 300
    #: the segmentation of depth frames (None: the defaults, without a floor when the camera
    #: has no extrinsics, i.e. no floor was found for it)
    segment: SegmentConfig | None = None
    guess_level: Level = Level(300, 600, 3, 4, 0.30)
    shape_tol: float = 0.03
    pose_tol: float = 3e-3
    seed: int = 0
    check: bool = True
    max_residual_p97_mm: float = 40.0
    max_shape_std: float = 5.0
    min_explained: float = 0.85
    explained_distance: float = 0.03
    pose_prior_dofs: tuple[str, ...] = ("ankle_l_flex", "ankle_r_flex")
    pose_prior: float = 1e-4
    mesh_weight: float = 0.3
    cloud_weight: float = 1.0
    floor_margin: float = 0.01
    floor_weight: float = 0.5
    floor_contact_vertices: int = 20
    # Model points projecting outside the image or within this many pixels (of the input
    # frame's resolution) of its border get no mesh -> cloud pair: the data there is cut off.
    border_margin_px: float = 3.0
    # ... nor those within this distance (metres, camera z) of the segmentation's depth
    # range limits or beyond them (the depth noise straddles the range gate).
    range_margin: float = 0.05
