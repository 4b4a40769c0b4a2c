"""The executor machinery without Ray: tasks that fail are reported with their input while the
others complete, re-running skips finished work, a changed input runs again, records are
written atomically, and --executor ray without Ray fails with a clear message."""

from __future__ import annotations

import json
import os
import sys

import pytest

from torchtrack.cli import main
from torchtrack.errors import TorchtrackError
from torchtrack.scale import LocalExecutor, Task, import_ray, make_executor, run_tasks
from torchtrack.scale.executor import execute_task, finished
from torchtrack.scale.probe import FUNCTION, probe_tasks


def test_failure_is_reported_with_its_input_and_the_rest_completes(tmp_path):
    tasks = probe_tasks(tmp_path, [1, 2, 3, 4], fail=(3,))
    report = run_tasks(LocalExecutor(progress=False), tasks, progress=False)
    assert [o.status for o in report.outcomes] == ["done", "done", "failed", "done"]
    bad = report.failed[0]
    assert bad.label == "probe value 3" and "probe input 3 is bad" in bad.error and "Traceback" in bad.traceback
    assert report.failure_lines() == [f"FAILED probe value 3: {bad.error}"]
    for v in (1, 2, 4):  # independent check: the files the tasks wrote
        assert (tmp_path / f"probe_{v}.txt").read_text() == f"{v * v}\n"
    assert not (tmp_path / "probe_3.txt").exists() and not (tmp_path / "probe_3.json").exists()
    assert not list(tmp_path.glob(".*.tmp")), "temp files left behind"


def test_rerun_skips_finished_work_and_redoes_failed(tmp_path):
    first = run_tasks(LocalExecutor(progress=False), probe_tasks(tmp_path, [1, 2, 3], fail=(2,)), progress=False)
    stamp = os.stat(tmp_path / "probe_1.txt").st_mtime_ns
    again = run_tasks(LocalExecutor(progress=False), probe_tasks(tmp_path, [1, 2, 3]), progress=False)
    assert [o.status for o in first.outcomes] == ["done", "failed", "done"]
    assert [o.status for o in again.outcomes] == ["skipped", "done", "skipped"]
    assert again.outcomes[0].result == first.outcomes[0].result
    assert os.stat(tmp_path / "probe_1.txt").st_mtime_ns == stamp
    # the record names its identity: other parameters, or a missing output, run the task again
    changed = probe_tasks(tmp_path, [1], seconds=0.01)
    assert finished(changed[0]) is None
    (tmp_path / "probe_3.txt").unlink()
    assert execute_task(probe_tasks(tmp_path, [3])[0]).status == "done"


def test_changed_input_file_runs_again(tmp_path):
    src = tmp_path / "input.txt"
    src.write_text("a")
    task = Task("t", FUNCTION, {"out": str(tmp_path / "o.txt"), "value": 5}, str(tmp_path / "t.json"), "t",
                inputs=(str(src),))
    assert execute_task(task).status == "done"
    assert execute_task(task).status == "skipped"
    src.write_text("bb")
    assert execute_task(task).status == "done"
    rec = json.loads((tmp_path / "t.json").read_text())
    assert rec["result"]["square"] == 25 and rec["input"] == "t"


def test_task_runs_on_one_torch_thread_and_restores(tmp_path):
    import torch

    from torchtrack.runtime import torch_threads

    with torch_threads(2):
        o = execute_task(probe_tasks(tmp_path, [7])[0])
        assert torch.get_num_threads() == 2
    assert o.status == "done" and o.result["torch_threads"] == 1


def test_duplicate_keys_are_refused(tmp_path):
    t = probe_tasks(tmp_path, [1])[0]
    with pytest.raises(TorchtrackError, match="not unique"):
        run_tasks(LocalExecutor(progress=False), [t, t], progress=False)


def test_missing_ray_fails_with_a_clear_message(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, installed or not
    with pytest.raises(TorchtrackError, match=r"pip install 'torchtrack\[ray\]'"):
        import_ray()
    with pytest.raises(TorchtrackError, match="needs Ray"):
        make_executor("ray")
    code = main(["benchmark", "--quick", "--executor", "ray", "--out", str(tmp_path / "b"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and "torchtrack[ray]" in err and "--executor local" in err
    assert not (tmp_path / "b" / "results.json").exists()


def test_executor_usage_errors(tmp_path, capsys):
    assert main(["benchmark", "--quick", "--workers", "2", "--out", str(tmp_path / "b")]) == 2
    assert main(["benchmark", "--quick", "--ray-address", "auto", "--out", str(tmp_path / "b")]) == 2
    assert "needs --executor ray" in capsys.readouterr().err
