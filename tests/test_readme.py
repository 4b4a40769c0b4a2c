"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    out = capsys.readouterr().out
    m = re.search(r"joint error ([0-9.]+) mm", out)
    assert m, out
    # the tracker on its own fitted body: measured 6.7 mm (offset-normalised joint error); the bound
    # is about 2x, and trackers that do nothing fail it with this metric: the standing pose at the true
    # pelvis scores 15.5 mm, the first frame's true pose held 24.3 mm (a constant offset per joint is
    # removed by the metric, so these are far below their plain errors)
    bound = 13.5
    assert 0 < float(m.group(1)) < bound
    for name, err in _do_nothing_errors(namespace).items():
        assert err > bound, (name, err)


def _do_nothing_errors(ns: dict) -> dict[str, float]:
    """joint_tracking_error (mm) of the standing pose at the true pelvis and of the first frame held."""
    import torch

    from torchtrack.body import poses as named_poses
    from torchtrack.evaluate import joint_tracking_error

    model, person, gt = ns["model"], ns["person"], ns["gt"]
    J, R, q = torch.as_tensor(gt.joints), torch.as_tensor(gt.rotations), torch.as_tensor(gt.pose)
    stand = named_poses.calibration_pose().expand(q.shape[0], -1).clone()
    stand[:, :3] = q[:, :3]
    standing = model.pose_rest(person.rest_vertices[None].expand(q.shape[0], -1, -1), stand, normals=False).joints
    frozen = J[:1].expand_as(J).clone()
    return {"standing": 1000 * float(joint_tracking_error(standing, J, R).mean),
            "frozen": 1000 * float(joint_tracking_error(frozen, J, R).mean)}
