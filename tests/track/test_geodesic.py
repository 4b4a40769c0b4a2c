"""Geodesic extrema: graph construction, synthetic shapes with known extrema, rendered bodies."""

import math

import numpy as np
import pytest
import torch
from scipy.sparse.csgraph import dijkstra

from torchtrack.body import Actor, poses
from torchtrack.errors import TorchtrackError
from torchtrack.sensor.render import render_depth
from torchtrack.track import features as ft
from torchtrack.track.geodesic import geodesic_extrema, label_by_reference, label_extrema, pixel_graph

pytestmark = pytest.mark.usefixtures("one_thread")


def _plane_points(H, W, pitch=0.01, depth=2.0):
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    return np.stack([u * pitch, v * pitch, np.full((H, W), depth)], -1).astype(np.float64)


def test_graph_distances_on_a_plane_follow_the_8_neighbour_metric():
    pts = _plane_points(20, 30)
    mask = np.ones((20, 30), bool)
    g, flat = pixel_graph(mask, pts, max_edge=0.05)
    d = dijkstra(g, directed=False, indices=0)
    # Closed form for 8-neighbour paths: max + (sqrt2 - 1) min of the offsets, times the pitch.
    v, u = np.divmod(flat, 30)
    expect = 0.01 * (np.maximum(u, v) + (math.sqrt(2) - 1) * np.minimum(u, v))
    np.testing.assert_allclose(d, expect, atol=1e-9)


def test_edges_across_depth_jumps_are_cut():
    pts = _plane_points(10, 20)
    pts[:, 10:, 2] += 0.2           # the right half 20 cm further away: touching in the image only
    g, _ = pixel_graph(np.ones((10, 20), bool), pts, max_edge=0.06)
    d = dijkstra(g, directed=False, indices=0)
    assert np.isinf(d.reshape(10, 20)[:, 10:]).all() and np.isfinite(d.reshape(10, 20)[:, :10]).all()


def test_extrema_of_a_plus_shape_are_its_arm_tips():
    H = W = 61
    mask = np.zeros((H, W), bool)
    mask[28:33, :] = True
    mask[:, 28:33] = True
    pts = torch.as_tensor(_plane_points(H, W))
    e = geodesic_extrema(torch.as_tensor(mask), pts, num=4, stride=1)
    tips = {(int(r), int(c)) for r, c in e.pixels}
    # Each extremum is a corner of one arm's end (row or column 0 / 60).
    ends = sorted("top" if r == 0 else "bottom" if r == 60 else "left" if c == 0 else "right" for r, c in tips)
    assert ends == ["bottom", "left", "right", "top"]
    assert float(e.distances[0]) == pytest.approx(float(e.centroid_distances[0]))
    assert (e.distances[1:] <= e.distances[:-1] + 1e-9).all()      # found in non-increasing order
    torch.testing.assert_close(e.pairwise, e.pairwise.T, atol=1e-9, rtol=0)


def test_empty_mask_is_refused():
    with pytest.raises(TorchtrackError, match="empty"):
        geodesic_extrema(torch.zeros(4, 4, dtype=torch.bool), torch.zeros(4, 4, 3))


@pytest.mark.parametrize("actor_name,pose_name", [("mean", "calibration"), ("M1", "rest"), ("F1", "calibration")])
def test_extrema_of_a_rendered_body_land_at_head_hands_and_feet(body_model, camera, actor_name, pose_name):
    actor = Actor.mean(body_model) if actor_name == "mean" else Actor.benchmark(body_model, actor_name)
    pose = poses.calibration_pose() if pose_name == "calibration" else poses.rest_pose()
    out = body_model.pose_rest(actor.rest_vertices[None], pose, normals=False)
    depth = render_depth(out.vertices, body_model.faces, camera, visibility=False).depth[0]
    e = geodesic_extrema(depth > 0, camera.backproject_world(depth))
    lab = label_extrema(e, ft.camera_yaw(camera))
    truth = out.vertices[0, ft.feature_vertex_ids(body_model)]
    joints = ft.effector_joint_points(out.joints)[0]
    err = (lab.points - truth).norm(dim=1)
    assert float(err.max()) < 0.10, err
    # against the skeleton's end effectors: hands and feet close, the head extremum above the skull base
    assert float((lab.points[1:] - joints[1:]).norm(dim=1).max()) < 0.12
    assert 0.08 < float(lab.points[0, 2] - joints[0, 2]) < 0.25
    assert torch.equal(lab.order, label_by_reference(e.points, truth).order)
    assert not lab.ambiguous_sides


def test_label_by_reference_undoes_a_permutation(gen):
    ref = torch.randn(5, 3, generator=gen)
    perm = torch.tensor([3, 0, 4, 1, 2])
    pts = ref[perm] + 0.01 * torch.randn(5, 3, generator=gen)
    lab = label_by_reference(pts, ref)
    torch.testing.assert_close(lab.points, pts[lab.order])
    assert torch.equal(perm[lab.order], torch.arange(5))
