"""fit_shape end to end: an in-span body from noise-free depth, inputs, bad input, the report, the CLI."""

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from torchtrack.sensor.segment import SegmentConfig
from torchtrack.body import Actor
from torchtrack.errors import TorchtrackError
from torchtrack.fit import DEFAULT_LEVELS, FitConfig, Level, fit_shape
from torchtrack.fit.report import write_report

from fit_helpers import calibration_poses, render_frames

QUICK = (Level(300, 600, 6, 3, 0.3, 0.1), Level(1000, 2500, 2, 3, 0.1, trim=4.0))


def test_in_span_body_is_recovered(span_case, model13):
    """Noise-free front/back depth of phi ~ N(0, 1): shape within 0.05 std, vertices within 1 mm."""
    phi, _, r = span_case
    err = (r.shape - phi[0]).abs()
    assert float(err.max()) < 0.05, err
    rest_err = (model13.rest_vertices(r.shape[None]) - model13.rest_vertices(phi)).norm(dim=-1)
    assert float(rest_err.max()) < 1e-3
    posed_err = (model13(r.shape[None].expand(2, -1), r.poses).vertices
                 - model13(phi.expand(2, -1), calibration_poses()).vertices).norm(dim=-1)
    assert float(posed_err.max()) < 1e-3
    assert r.residual_p97_mm < 1.0 and r.residual_median_mm < 0.2


def test_result_record(span_case):
    _, frames, r = span_case
    assert len(r.energy) == len(r.time_s) == r.iterations > 0
    assert all(b >= a for a, b in zip(r.time_s, r.time_s[1:]))
    assert r.energy[-1] < r.energy[0] / 100
    assert [n for n, _ in r.views] == ["front", "back"]
    assert [c.points.shape[0] for c in r.clouds] == [int((f > 0).sum()) for f in frames]
    assert r.residual_median_mm <= r.residual_mean_mm <= r.residual_p97_mm
    assert r.plausible and r.problem == ""
    figs = r.figures()
    json.dumps(figs)  # JSON-ready
    assert figs["num_points"] == [c.points.shape[0] for c in r.clouds]


def test_report_files_and_actor_round_trip(span_case, model13, tmp_path):
    import trimesh

    _, _, r = span_case
    files = write_report(tmp_path / "out", r, model13, "alice")
    actor = Actor.load(files.actor, model13)
    assert actor.name == "alice" and actor.source == "fit"
    assert torch.allclose(actor.shape, r.shape)
    assert torch.allclose(actor.rest_vertices, model13.rest_vertices(r.shape[None])[0])
    mesh = trimesh.load(files.mesh, process=False)
    assert mesh.vertices.shape == (model13.num_vertices, 3) and len(mesh.faces) == model13.faces.shape[0]
    assert np.allclose(mesh.vertices, actor.rest_vertices.numpy(), atol=1e-6)
    doc = json.loads(files.figures.read_text())
    assert doc["residual_p97_mm"] == pytest.approx(r.residual_p97_mm)
    assert files.residuals.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_point_cloud_input_matches_depth_input(span_case, model13, near_camera):
    """Segmented world-frame clouds (N, 3) give the same fit as the depth images they came from."""
    phi, frames, _ = span_case
    clouds = [near_camera.backproject_world(f)[f > 0] for f in frames]
    cfg = FitConfig(check=False, pose_prior=0.0, levels=QUICK)
    a = fit_shape(clouds, near_camera, ["front", "back"], model=model13, config=cfg)
    b = fit_shape(frames, near_camera, ["front", "back"], model=model13,
                  config=dataclasses.replace(cfg, segment=SegmentConfig(floor=None)))
    assert a.clouds[0].pixels is None and b.clouds[0].pixels is not None
    assert torch.allclose(a.shape, b.shape, atol=1e-4)
    assert a.residual_p97_mm < 3.0  # only the coarse levels ran


@pytest.mark.parametrize("view", ["front", "back"])
def test_view_is_guessed(model13, near_camera, view):
    """A frame of either view, views not given: the guess picks the right one (a guesser that always
    answered one view would fail one of the two cases) and the fitted yaw agrees."""
    phi = torch.randn(1, 13, generator=torch.Generator().manual_seed(9))
    k = ("front", "back").index(view)
    frame = render_frames(model13, phi, near_camera, calibration_poses()[k:k + 1])
    cfg = FitConfig(check=False, levels=QUICK[:1], segment=SegmentConfig(floor=None))
    r = fit_shape(frame, near_camera, None, model=model13, config=cfg)
    assert r.views[0][0] == view
    true_yaw = float(calibration_poses()[k, 3])
    assert abs(math.remainder(float(r.poses[0, 3]) - true_yaw, 2 * math.pi)) < 0.1


def test_bad_input_messages(model13, near_camera):
    empty = torch.zeros(near_camera.shape)
    with pytest.raises(TorchtrackError, match="anybody in view"):
        fit_shape([empty], near_camera, ["front"], model=model13)
    with pytest.raises(TorchtrackError, match="anybody in view"):
        fit_shape([torch.zeros(10, 3)], near_camera, ["front"], model=model13)
    with pytest.raises(TorchtrackError, match="intrinsics"):
        fit_shape([empty], None, ["front"], model=model13)
    with pytest.raises(TorchtrackError, match="camera is 640x480"):
        fit_shape([torch.zeros(240, 320)], near_camera, ["front"], model=model13)
    with pytest.raises(TorchtrackError, match="view must be"):
        fit_shape([empty], near_camera, ["sideways"], model=model13)


def test_a_box_is_not_a_person(model13, near_camera):
    import trimesh

    from torchtrack.sensor.render import render_depth

    box = trimesh.creation.box(extents=(0.5, 0.3, 1.7))
    box.apply_translation((0, 0, 0.85))
    depth = render_depth(torch.tensor(box.vertices, dtype=torch.float32), torch.tensor(box.faces),
                         near_camera).depth
    cfg = FitConfig(levels=QUICK, segment=SegmentConfig(floor=None))
    with pytest.raises(TorchtrackError, match="does not explain the depth data|implausible|lie within"):
        fit_shape([depth, depth], near_camera, ["front", "back"], model=model13, config=cfg)


def test_default_levels_end_with_all_points():
    last = DEFAULT_LEVELS[-1]
    assert last.num_cloud is None and last.num_mesh is None
    assert all(a.max_distance >= b.max_distance for a, b in zip(DEFAULT_LEVELS, DEFAULT_LEVELS[1:]))


def _cli(argv):
    from torchtrack.cli import calibrate

    parser = argparse.ArgumentParser(prog="torchtrack")
    calibrate.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["calibrate", *argv])
    return args.func(args)


def test_cli_calibrate(span_case, near_camera, tmp_path, capsys):
    _, frames, _ = span_case
    for name, f in zip(("front", "back"), frames):
        np.save(tmp_path / f"{name}.npy", (f.numpy() * 1000).round().astype(np.uint16))
    with pytest.raises(TorchtrackError, match="no camera intrinsics"):
        _cli([str(tmp_path / "front.npy"), str(tmp_path / "back.npy"), "--out", str(tmp_path / "o")])
    with pytest.raises(TorchtrackError, match="incomplete intrinsics"):
        _cli([str(tmp_path / "front.npy"), "--fx", "580", "--out", str(tmp_path / "o")])
    near_camera.save_json(tmp_path / "camera.json")
    code = _cli([str(tmp_path / "front.npy"), str(tmp_path / "back.npy"), "--out", str(tmp_path / "o"),
                 "--name", "bob", "--threads", "1"])
    assert code == 0
    assert "residual mean" in capsys.readouterr().out
    for f in ("bob.actor.npz", "bob.ply", "bob_residuals.png", "bob_report.json"):
        assert (tmp_path / "o" / f).exists()
