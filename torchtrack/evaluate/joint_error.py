"""Joint tracking error (paper Sect. IV-B) with per-joint local offset normalisation.

Trackers place their joints at slightly different anatomical spots than the
ground-truth skeleton. The paper therefore removes, per joint, the *mean local
displacement*: the displacement of the tracked joint measured in the local frame of
the ground-truth joint, averaged over the sequence. With ``R_t`` the ground-truth
joint rotation (world-from-joint-local), ``g_t`` its position and ``p_t`` the tracked
position::

    d_t  = R_t^T (p_t - g_t)            local displacement, (T, J, 3)
    p'_t = p_t - R_t mean_t(d_t)        offset-normalised tracked joint
    e_t  = |p'_t - g_t| = |d_t - mean_t(d_t)|

A displacement that is constant in the joint's local frame (a marker glued to the
bone) is removed exactly, however the joint rotates; an error that changes over time
is not. Frames or joints with non-finite input (mocap gaps) are left out of every mean.
Glossary: T frames, J joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError

DEFAULT_JOINTS = sk.EVAL_JOINT_INDICES


@dataclass(frozen=True)
class JointError:
    """Joint tracking error of one sequence (metres).

    mean () offset-normalised error over all joints and valid frames; mean_plain ()
    the same without normalisation; per_joint (J,) and per_joint_plain (J,) means over
    frames; per_frame (T,) and per_frame_plain (T,) means over joints (NaN where a frame
    has no valid joint); offsets (J, 3) the mean local displacement that was removed;
    normalised (T, J, 3) the offset-normalised tracked joints p'; valid (T, J) bool;
    joint_names the J names.
    """

    mean: torch.Tensor
    mean_plain: torch.Tensor
    per_joint: torch.Tensor
    per_joint_plain: torch.Tensor
    per_frame: torch.Tensor
    per_frame_plain: torch.Tensor
    offsets: torch.Tensor
    normalised: torch.Tensor
    valid: torch.Tensor
    joint_names: tuple[str, ...]

    def per_joint_mm(self) -> dict[str, float]:
        """Per-joint normalised error in millimetres, by joint name (for reports)."""
        return {n: 1000.0 * float(e) for n, e in zip(self.joint_names, self.per_joint)}


def _joint_names(indices: Sequence[int] | None, num_joints: int) -> tuple[str, ...]:
    if indices is not None and tuple(indices) == tuple(DEFAULT_JOINTS):
        return tuple(sk.EVAL_JOINTS)
    idx = range(num_joints) if indices is None else indices
    if num_joints == sk.NUM_JOINTS:
        return tuple(sk.JOINT_NAMES[i] for i in idx)
    return tuple(f"joint_{i}" for i in idx)


def _masked_mean(x: torch.Tensor, w: torch.Tensor, dim) -> torch.Tensor:
    """Mean of x over dim with 0/1 weights w (same shape); NaN where all weights are 0."""
    return (x * w).sum(dim) / w.sum(dim)


def local_displacements(tracked: torch.Tensor, gt: torch.Tensor, gt_rotations: torch.Tensor) -> torch.Tensor:
    """d = R^T (p - g): tracked (T, J, 3) relative to gt (T, J, 3) in the frames gt_rotations (T, J, 3, 3)."""
    return torch.einsum("tjba,tjb->tja", gt_rotations, tracked - gt)


def joint_tracking_error(tracked: torch.Tensor, gt: torch.Tensor, gt_rotations: torch.Tensor,
                         joint_indices: Sequence[int] | None = DEFAULT_JOINTS,
                         joint_names: Sequence[str] | None = None,
                         valid: torch.Tensor | None = None) -> JointError:
    """Offset-normalised joint tracking error.

    tracked (T, J, 3) tracked joints, gt (T, J, 3) ground-truth joints, gt_rotations
    (T, J, 3, 3) ground-truth joint rotations (world-from-joint-local), all in one world
    frame and temporally aligned (see :mod:`torchtrack.evaluate.calibration`).
    joint_indices selects joints along J (default: the paper's 20 semantic joints,
    :data:`torchtrack.body.skeleton.EVAL_JOINT_INDICES`, which index the 51-joint
    skeleton); None keeps all J. valid (T,) or (T, J) bool marks usable samples
    (default: finite ones). Works in float32/float64 on any device.
    """
    if tracked.shape != gt.shape or tracked.ndim != 3 or tracked.shape[-1] != 3:
        raise TorchtrackError(f"tracked and gt joints must both be (T, J, 3), got "
                              f"{tuple(tracked.shape)} and {tuple(gt.shape)}")
    if gt_rotations.shape != (*gt.shape, 3):
        raise TorchtrackError(f"gt_rotations must be (T, J, 3, 3) = {(*gt.shape, 3)}, got {tuple(gt_rotations.shape)}")
    num_joints = tracked.shape[1]
    names = tuple(joint_names) if joint_names is not None else _joint_names(joint_indices, num_joints)
    if joint_indices is not None:
        if max(joint_indices) >= num_joints:
            raise TorchtrackError(f"joint index {max(joint_indices)} out of range for J = {num_joints} "
                                  "(pass joint_indices=None when the joints are already selected)")
        idx = torch.as_tensor(tuple(joint_indices), device=tracked.device)
        tracked, gt, gt_rotations = tracked[:, idx], gt[:, idx], gt_rotations[:, idx]
        if valid is not None and valid.ndim == 2 and valid.shape[1] == num_joints:
            valid = valid[:, idx]
    if len(names) != tracked.shape[1]:
        raise TorchtrackError(f"{len(names)} joint names for {tracked.shape[1]} joints")
    return _normalised_error(tracked, gt, gt_rotations, _valid_mask(tracked, gt, gt_rotations, valid), names)


def _valid_mask(tracked, gt, rotations, valid) -> torch.Tensor:
    finite = (torch.isfinite(tracked).all(-1) & torch.isfinite(gt).all(-1)
              & torch.isfinite(rotations).flatten(-2).all(-1))
    if valid is None:
        return finite
    valid = valid.to(torch.bool)
    if valid.ndim == 1:
        valid = valid[:, None]
    return finite & valid.expand_as(finite)


def _normalised_error(tracked, gt, rotations, valid, names) -> JointError:
    w = valid.to(tracked.dtype)
    zero = torch.zeros((), dtype=tracked.dtype, device=tracked.device)
    # Invalid samples are zeroed before any arithmetic so their NaNs cannot leak through 0 * NaN.
    tracked, gt = [torch.where(valid[..., None], x, zero) for x in (tracked, gt)]
    rotations = torch.where(valid[..., None, None], rotations, zero)
    d = local_displacements(tracked, gt, rotations)
    offsets = _masked_mean(d, w[..., None], 0)  # (J, 3)
    offsets = torch.nan_to_num(offsets)  # joints never valid: nothing to remove
    normalised = tracked - torch.einsum("tjab,jb->tja", rotations, offsets)
    err = (normalised - gt).norm(dim=-1)
    plain = (tracked - gt).norm(dim=-1)
    return JointError(
        mean=_masked_mean(err, w, (0, 1)), mean_plain=_masked_mean(plain, w, (0, 1)),
        per_joint=_masked_mean(err, w, 0), per_joint_plain=_masked_mean(plain, w, 0),
        per_frame=_masked_mean(err, w, 1), per_frame_plain=_masked_mean(plain, w, 1),
        offsets=offsets, normalised=normalised, valid=valid, joint_names=names)
