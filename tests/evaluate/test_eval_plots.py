import cv2
import numpy as np
import pytest
import torch

from torchtrack.evaluate import joint_tracking_error, plots


def _read_rgb(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} is not a readable PNG"
    return img[..., ::-1]


def test_distance_colors_cyan_to_magenta():
    c = plots.distance_colors(np.array([0.0, 0.0125, 0.025, 0.1, -1.0]))
    assert c.tolist() == [[0, 255, 255], [128, 128, 255], [255, 0, 255], [255, 0, 255], [0, 255, 255]]


def test_distance_map_png_round_trip(tmp_path):
    mask = np.zeros((6, 8), bool)
    mask[1:4, 2:6] = True
    d = np.linspace(0.0, 0.03, int(mask.sum()))
    d[3] = np.nan
    path = plots.save_distance_map_png(tmp_path / "sub" / "dmap.png", mask, d)
    img = _read_rgb(path)
    assert img.shape == (6, 8, 3)
    assert (img[~mask] == 255).all()  # white background
    expected = plots.distance_colors(np.nan_to_num(d))
    expected[3] = 128
    np.testing.assert_array_equal(img[mask], expected)  # row-major order of the mask
    # (H, W) distances give the same picture
    full = np.zeros(mask.shape)
    full[mask] = d
    np.testing.assert_array_equal(plots.distance_map_image(mask, full), img)
    with pytest.raises(ValueError):
        plots.distance_map_image(mask, d[:-1])
    assert not list(tmp_path.glob("sub/.*.tmp"))  # atomic write left no temp file


def test_error_plots_are_written(tmp_path):
    T = 90
    curves = {"Baak et al.": 0.05 + 0.01 * np.sin(np.arange(T) / 5), "ours": torch.full((T,), 0.03)}
    p1 = plots.plot_error_curves(tmp_path / "curve.png", curves, fps=30.0, marker_time=1.5, title="F1 D1")
    p2 = plots.plot_error_bars(tmp_path / "bars.png", ["M1D1", "M1D2"], {"SDK": [0.09, 0.1], "ours": [0.07, 0.08]},
                               annotate=True)
    gt = torch.randn(10, 51, 3, dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64).expand(10, 51, 3, 3)
    res = {"ours": joint_tracking_error(gt + 0.01 * torch.randn_like(gt), gt, R)}
    p3 = plots.plot_joint_errors(tmp_path / "joints.png", res)
    for p in (p1, p2, p3):
        img = _read_rgb(p)
        assert img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 5  # not blank
    with pytest.raises(ValueError):
        plots.plot_error_bars(tmp_path / "bad.png", ["a", "b"], {"x": [1.0]})


def test_vertex_error_rendering(tmp_path):
    # Two triangles facing the front camera (normals -Y): both visible in the front view,
    # culled in the back view; a masked vertex turns its faces grey.
    v = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 1.0]])
    f = np.array([[0, 2, 1], [2, 3, 1]])
    poly, ids, facing = plots.project_view(v, f, "front")
    assert sorted(ids.tolist()) == [0, 1] and np.allclose(facing, 1.0)
    assert plots.project_view(v, f, "back")[1].size == 0
    # Painter's order: the face nearer to the viewer (smaller y) comes last.
    v2 = v.copy()
    v2[3, 1] = -0.5
    order = plots.project_view(v2, f, "front")[1]
    assert order.tolist()[-1] == 1
    path = plots.render_vertex_errors(tmp_path / "shape.png", v, f, np.array([0.0, 0.01, 0.02, 0.03]),
                                      mask=np.array([True, True, True, False]), views=("front",))
    assert _read_rgb(path).std() > 5
