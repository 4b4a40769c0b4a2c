"""Shape error (paper Sect. III-C): vertex-to-vertex distance after pose compensation.

Two shapes given as rest meshes on the same topology (estimated and ground truth)
are compared as follows: the ground truth is posed in the standard pose chi_0
(``pose = 0``); the estimated shape is posed with the pose chi* that best fits that
mesh (only the 31 pose DoF are optimised, the shape stays fixed), because a
different shape may also shift the joints and so the assumed pose. With trivial
vertex correspondences the fit is a Gauss-Newton (Levenberg-Marquardt damped)
least-squares problem over the evaluated vertices. The error is the per-vertex Euclidean
distance, summarised by mean, standard deviation and maximum over the vertices
outside the head (the head is poorly represented by the shape model).
Glossary: P vertices, K skin influences per vertex.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from ..body import skeleton as sk
from ..errors import TorchtrackError

log = logging.getLogger(__name__)
HEAD_JOINT = sk.JOINT_NAMES.index("head")


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`compensate_pose`: pose (31,), posed vertices (P, 3), rms () residual
    over the fitted vertices (metres), iterations run, converged flag."""

    pose: torch.Tensor
    vertices: torch.Tensor
    rms: torch.Tensor
    iterations: int
    converged: bool


@dataclass(frozen=True)
class ShapeError:
    """Vertex-to-vertex shape error (metres): mean, std (population), max over the
    evaluated vertices; per_vertex (P,) distances (all vertices); mask (P,) bool of the
    evaluated vertices (head excluded); fit the pose compensation (None if skipped)."""

    mean: torch.Tensor
    std: torch.Tensor
    max: torch.Tensor
    per_vertex: torch.Tensor
    mask: torch.Tensor
    fit: PoseFit | None


def head_vertex_mask(skin_joints: torch.Tensor, skin_weights: torch.Tensor,
                     head_joint: int = HEAD_JOINT) -> torch.Tensor:
    """(P,) bool: vertices whose dominant skin influence (skin_joints, skin_weights (P, K)) is the head."""
    dominant = skin_joints.gather(1, skin_weights.argmax(dim=1, keepdim=True))[:, 0]
    return dominant == head_joint


def model_head_mask(model) -> torch.Tensor:
    """Head vertex mask (P,) of a BodyModel (its skin buffers, else the model artifact)."""
    if hasattr(model, "skin_joints") and hasattr(model, "skin_weights"):
        return head_vertex_mask(model.skin_joints, model.skin_weights)
    from ..body.model_data import load_body_model_data

    data = load_body_model_data()
    return head_vertex_mask(torch.as_tensor(data.skin_joints).long(), torch.as_tensor(data.skin_weights))


def _posed(model, rest: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    return model.pose_rest(rest[None], pose[None], normals=False).vertices[0]


def _pose_jacobian(model, rest: torch.Tensor, pose: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """d vertices[idx] / d pose, (V, 3, 31): the model's analytic Jacobian, else forward-mode autograd."""
    if hasattr(model, "pose_jacobian_rest"):
        return model.pose_jacobian_rest(rest[None], pose[None], vertex_indices=idx).vertices_pose[0]
    fn = lambda q: _posed(model, rest, q)[idx]  # noqa: E731
    return torch.func.jacfwd(fn)(pose)


def compensate_pose(model, rest_vertices: torch.Tensor, target: torch.Tensor,
                    init_pose: torch.Tensor | None = None, fit_mask: torch.Tensor | None = None,
                    max_iterations: int = 50, rel_tol: float = 1e-5, step_tol: float = 1e-7) -> PoseFit:
    """Pose (31,) that best maps rest_vertices (P, 3) onto target (P, 3) vertex by vertex.

    Levenberg-Marquardt over ``model.pose_rest`` with its analytic pose Jacobian.
    fit_mask (P,) bool restricts the residuals (default: all vertices). Runs in the
    model's dtype (pass a float64 model for sub-micrometre agreement). Stops when the
    cost falls by less than ``rel_tol`` (relative) or the largest step is below
    ``step_tol`` (radians or metres).
    """
    dtype, device = model.template.dtype, model.template.device
    rest, target = rest_vertices.to(device, dtype), target.to(device, dtype)
    if rest.shape != target.shape or rest.ndim != 2 or rest.shape[1] != 3:
        raise TorchtrackError(f"rest_vertices and target must both be (P, 3), got "
                              f"{tuple(rest.shape)} and {tuple(target.shape)}")
    pose = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device) if init_pose is None \
        else init_pose.to(device, dtype).clone()
    idx = torch.arange(rest.shape[0], device=device) if fit_mask is None \
        else fit_mask.to(device).nonzero()[:, 0]

    def cost(q):
        r = (_posed(model, rest, q)[idx] - target[idx]).reshape(-1)
        return r, r @ r

    r, c = cost(pose)
    lam, converged, it = 1e-4, False, 0
    for it in range(1, max_iterations + 1):
        J = _pose_jacobian(model, rest, pose, idx).reshape(-1, sk.NUM_DOF)
        A, g = J.T @ J, J.T @ r
        for _ in range(10):  # raise the damping until the step lowers the cost
            damp = lam * torch.diagonal(A).clamp_min(1e-12)
            step = torch.linalg.solve(A + torch.diag(damp), -g)
            r_new, c_new = cost(pose + step)
            if c_new <= c:
                break
            lam *= 10.0
        if c_new > c:
            converged = True  # no descent direction left at this precision
            break
        pose, decrease, r, c = pose + step, float(c - c_new), r_new, c_new
        lam = max(lam / 10.0, 1e-9)
        if float(step.abs().max()) < step_tol or decrease <= rel_tol * max(float(c), 1e-30):
            converged = True
            break
    rms = (c / idx.numel()).sqrt()
    log.debug("pose compensation: %d iterations, rms %.3g m", it, float(rms))
    return PoseFit(pose, _posed(model, rest, pose), rms, it, converged)


def shape_v2v_error(model, estimated_rest: torch.Tensor, gt_rest: torch.Tensor,
                    exclude_head: bool = True, compensate: bool = True,
                    fit_mask: torch.Tensor | None = None,
                    init_pose: torch.Tensor | None = None) -> ShapeError:
    """Vertex-to-vertex error between estimated_rest (P, 3) and gt_rest (P, 3).

    The ground truth is posed in the standard pose (``pose = 0``); with ``compensate``
    the estimated mesh is posed by :func:`compensate_pose` to fit it (paper Sect. III-C),
    otherwise also in the standard pose. ``exclude_head`` leaves head vertices (dominant
    skin joint 'head') out of mean, std and max, and by default out of the pose fit too
    (a badly represented head would otherwise tilt the body's fitted pose); fit_mask
    (P,) bool overrides the fitted vertices and init_pose (31,) starts the fit (default:
    the standard pose).
    """
    dtype, device = model.template.dtype, model.template.device
    zero = torch.zeros(sk.NUM_DOF, dtype=dtype, device=device)
    gt_rest, estimated_rest = gt_rest.to(device, dtype), estimated_rest.to(device, dtype)
    target = _posed(model, gt_rest, zero)
    mask = ~model_head_mask(model).to(device) if exclude_head else \
        torch.ones(target.shape[0], dtype=torch.bool, device=device)
    fit_mask = mask if fit_mask is None else fit_mask
    fit = (compensate_pose(model, estimated_rest, target, init_pose=init_pose, fit_mask=fit_mask)
           if compensate else None)
    posed = fit.vertices if fit is not None else _posed(model, estimated_rest, zero)
    per_vertex = (posed - target).norm(dim=-1)
    e = per_vertex[mask]
    return ShapeError(mean=e.mean(), std=e.std(unbiased=False), max=e.max(),
                      per_vertex=per_vertex, mask=mask, fit=fit)
