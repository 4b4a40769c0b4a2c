"""The Ray executor on a local Ray (num_cpus=2): the same outcomes as the local executor, a task
that raises and a task whose worker dies are reported with their input while the others complete,
and re-running skips finished work without submitting it."""

from __future__ import annotations

import os

import pytest

from torchtrack.scale import LocalExecutor, RayExecutor, run_tasks
from torchtrack.scale.probe import probe_tasks

pytest.importorskip("ray", reason="Ray is not installed (pip install 'torchtrack[ray]'; CI installs it)")


def _strip(report):
    """(key, status, result without the worker's pid and the output folder) per task."""
    return [(o.key, o.status, None if o.result is None else
             {k: v for k, v in o.result.items() if k not in ("pid", "outputs")}) for o in report.outcomes]


def test_ray_matches_local_and_isolates_failures(local_ray, tmp_path):
    values = [1, 2, 3, 4, 5]
    local = run_tasks(LocalExecutor(progress=False), probe_tasks(tmp_path / "local", values, fail=(2,)),
                      progress=False)
    ex = RayExecutor(workers=2, retries=0)
    try:
        ray_run = run_tasks(ex, probe_tasks(tmp_path / "ray", values, seconds=0.2, fail=(2,), crash=(4,)),
                            progress=False)
    finally:
        ex.close()
    assert local_ray.is_initialized(), "the executor must not shut down a Ray it did not start"
    assert [o.status for o in ray_run.outcomes] == ["done", "failed", "done", "failed", "done"]
    raised, crashed = ray_run.outcomes[1], ray_run.outcomes[3]
    assert raised.label == "probe value 2" and "probe input 2 is bad" in raised.error
    assert crashed.label == "probe value 4" and "Worker" in crashed.error, crashed.error
    # the completed tasks agree with the local executor's (reference) results, and ran elsewhere
    ok = [0, 2, 4]
    assert [_strip(ray_run)[i][2] for i in ok] == [_strip(local)[i][2] for i in ok]
    assert all(ray_run.outcomes[i].result["pid"] != os.getpid() for i in ok)
    assert all(ray_run.outcomes[i].result["torch_threads"] == 1 for i in ok)
    for v in (1, 3, 5):
        assert (tmp_path / "ray" / f"probe_{v}.txt").read_text() == f"{v * v}\n"
    # re-run: the finished tasks are skipped in the driver, the failed ones run again
    ex = RayExecutor(workers=2, retries=0)
    try:
        again = run_tasks(ex, probe_tasks(tmp_path / "ray", values, seconds=0.2), progress=False)
    finally:
        ex.close()
    assert [o.status for o in again.outcomes] == ["skipped", "done", "skipped", "done", "skipped"]
    assert again.outcomes[0].result == ray_run.outcomes[0].result


def test_ray_address_that_cannot_be_reached(monkeypatch):
    from torchtrack.errors import TorchtrackError

    ex = RayExecutor(address="ray://127.0.0.1:1")
    monkeypatch.setattr(ex.ray, "is_initialized", lambda: False)

    def refuse(**kw):
        raise ConnectionError("refused")

    monkeypatch.setattr(ex.ray, "init", refuse)
    with pytest.raises(TorchtrackError, match="could not start or reach Ray"):
        ex.map(probe_tasks("/nonexistent", [1]), lambda o: None)
