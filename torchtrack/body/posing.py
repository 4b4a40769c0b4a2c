"""Records of one posing of :class:`~.model.BodyModel`: its pose-independent tables and the
result of a kinematics pass (shapes in the docstrings; R rotating joints, J joints, P vertices)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import bags
from . import kinematics as kin


class PoseTables(NamedTuple):
    """Pose-independent tables of one dtype and device (R rotating joints, 3 slots each, padded
    with zero axes and zero coupling: a padded slot is exactly the identity)."""

    angle_map: torch.Tensor  # (31, 3R): slot angles = pose @ angle_map
    rodrigues: torch.Tensor  # (6R, 27R) block rows K_s (sin part), then K_s^2 (1 - cos part), K_s = [a_s]x
    rodrigues_eye: torch.Tensor  # (27R,) I per slot, flattened
    axes: torch.Tensor  # (R, 3, 3) unit axis of slot k of joint r in row k (zero: padding)
    twist: torch.Tensor  # (R, 3, 31) coupling of slot k of joint r
    jumps: list  # pointer-doubling ancestor tables (3R + 1,) each, over the slot nodes
    last_slot: torch.Tensor  # (R,) node of each rotating joint's last slot
    joint_node: torch.Tensor  # (J,) node whose transform a joint follows
    slot_joint: torch.Tensor  # (3R,) joint id of each slot node's pivot
    parent: torch.Tensor  # (R,) node of the parent's last slot, 3R (identity) for the root
    subtree: torch.Tensor  # (R, R) [a, r] = 1 when r is an ancestor-or-self of a
    strict: torch.Tensor  # (J, R) [j, r] = 1 when rotating r is a strict ancestor of joint j
    weights: torch.Tensor  # (P, R) skin weights per rotating joint
    weights_T: torch.Tensor  # (R, P) the same, transposed
    eye: torch.Tensor  # (4, 4) identity
    skew: torch.Tensor  # (3, 9): (c @ skew).view(3, 3) = -[c]x = [c]x^T
    trans: torch.Tensor  # (3, 31) d point / d root translation
    trans6: torch.Tensor  # (6, 31) zeros above -trans
    pick: torch.Tensor  # (12, 3) rows 9-11: -identity
    skin: bags.SkinBags  # bag plans of the skin weights (whole-mesh skinning and Jacobians)
    regressor: bags.BagPlan  # joint regressor as bags over the vertices
    normals: bags.NormalPlan  # vertex normals of the faces
    dirs: dict  # S -> shape directions (3P, S); ("joints", S) -> joint directions (filled on first use)
    subsets: dict  # vertex subset key -> (ids, (bag plan, feature positions)) of the subset Jacobian (a few)


class Posing(NamedTuple):
    """One posing: kinematics (all J joints), transforms (B, R, 3, 4) skinning transforms of the
    rotating joints; from the small-batch path also G (B, 3R + 1, 4, 4) the global transforms of
    the slot nodes (last: identity)."""

    kinematics: kin.Kinematics
    transforms: torch.Tensor
    G: torch.Tensor | None
