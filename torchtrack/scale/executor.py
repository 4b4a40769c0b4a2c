"""Executors: a batch of tasks in this process (``local``) or on a Ray cluster (``ray``), by one function.

A :class:`Task` names its function (``"module:function"``, imported where the task runs) and its
parameters: file paths, names and numbers only, never live torch or faiss objects. Both executors
run :func:`execute_task`, which

* skips a task whose record file (JSON, beside the task's outputs) already holds the same
  identity (function, parameters and the size and modification time of its input files):
  re-running a batch skips finished work;
* runs the function on one torch (and one faiss) thread unless the task asks for more: tasks are
  many small tensor operations, and parallelism comes from running several tasks at once;
* writes the record atomically when the function returns (the function writes its own outputs
  atomically too), so a task killed half-way leaves no record and is run again next time.

A task that raises, or whose Ray worker dies, becomes a failed :class:`TaskOutcome` naming its
input (``label``); the other tasks complete. The driver gathers the outcomes (small records with
file paths) into a :class:`RunReport`.

Ray is imported only by :class:`RayExecutor`; without it, ``--executor ray`` fails with a message
that says how to install it. With a cluster, every node needs torchtrack installed and the
task paths on a file system that every node sees (the driver reads the tasks' outputs).
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import socket
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..errors import TorchtrackError
from ..io_utils import atomic_write_text

log = logging.getLogger(__name__)

RECORD_VERSION = 1
EXECUTORS = ("local", "ray")
Status = Literal["done", "skipped", "failed"]


@dataclass(frozen=True)
class Task:
    """One unit of work.

    key: unique among the batch, usable in file names; function: ``"module:function"``, called as
    ``function(**params, progress=bool)`` and returning a JSON-ready dict; params: JSON-ready
    values (paths as strings); record: the JSON file written when the task has finished;
    label: the task's input in words, for reports; inputs: files or folders whose size and
    modification time are part of the task's identity (a changed input runs the task again);
    threads: torch (and faiss) threads inside the task (one by default: parallelism comes from
    running several tasks at once).
    """

    key: str
    function: str
    params: Mapping[str, Any]
    record: str
    label: str
    inputs: tuple[str, ...] = ()
    threads: int = 1

    def identity(self) -> dict:
        """What a finished record must match for the task to be skipped."""
        return {"version": RECORD_VERSION, "function": self.function,
                "params": json.loads(json.dumps(dict(self.params))),
                "inputs": {p: file_stamp(p) for p in self.inputs}}


@dataclass(frozen=True)
class TaskOutcome:
    """How a task ended: status "done" (ran now), "skipped" (finished earlier) or "failed";
    result: the function's dict (None when failed); error: the failure in one line, traceback
    its full text; seconds: time inside the function; worker: "host:pid" where it ran."""

    key: str
    label: str
    status: Status
    result: dict | None = None
    error: str | None = None
    traceback: str | None = None
    seconds: float = 0.0
    worker: str = ""

    @property
    def ok(self) -> bool:
        return self.status != "failed"


@dataclass
class RunReport:
    """The outcomes of a batch, in the order of the tasks, and what the run cost (seconds):
    ``startup_s`` starting (or connecting to) the engine, ``wall_s`` the whole batch."""

    executor: str
    outcomes: list[TaskOutcome]
    wall_s: float
    startup_s: float = 0.0
    workers: int | None = None
    extra: dict = field(default_factory=dict)

    @property
    def failed(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    def count(self, status: Status) -> int:
        return sum(o.status == status for o in self.outcomes)

    def summary(self) -> str:
        """One line: counts, wall time, start-up."""
        return (f"{len(self.outcomes)} tasks on the {self.executor} executor: {self.count('done')} run, "
                f"{self.count('skipped')} skipped (finished earlier), {self.count('failed')} failed; "
                f"{self.wall_s:.1f} s (start-up {self.startup_s:.1f} s)")

    def failure_lines(self) -> list[str]:
        return [f"FAILED {o.label}: {o.error}" for o in self.failed]

    def to_dict(self) -> dict:
        return {"executor": self.executor, "workers": self.workers, "wall_s": self.wall_s,
                "startup_s": self.startup_s, **self.extra,
                "tasks": [{"key": o.key, "input": o.label, "status": o.status, "error": o.error,
                           "seconds": o.seconds, "worker": o.worker,
                           **({"traceback": o.traceback} if o.traceback else {})} for o in self.outcomes]}


# ------------------------------------------------------------------------ the task function
def file_stamp(path: str | os.PathLike) -> list | None:
    """(size, mtime_ns) of a file, or of every file in a folder (sorted by relative path); None if
    missing. Cheap (stat only): a changed input is noticed without reading it."""
    p = Path(path)
    if p.is_file():
        st = p.stat()
        return [st.st_size, st.st_mtime_ns]
    if p.is_dir():
        return [[str(f.relative_to(p)), f.stat().st_size, f.stat().st_mtime_ns]
                for f in sorted(p.rglob("*")) if f.is_file()]
    return None


def finished(task: Task) -> dict | None:
    """The record of a finished task with the same identity, or None."""
    path = Path(task.record)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("identity") != task.identity():
        return None
    outputs = rec.get("outputs", [])
    return rec if all(Path(o).exists() for o in outputs) else None


def _resolve(function: str) -> Callable[..., dict]:
    module, _, name = function.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise TorchtrackError(f"task function {function!r} cannot be imported: {exc}") from exc


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def execute_task(task: Task, progress: bool = False) -> TaskOutcome:
    """Run one task where it lands (this process, or a Ray worker): skip it when finished, else
    call its function on one torch thread and write its record. Exceptions become a failed outcome.

    The function returns a dict; its "outputs" entry (a list of paths, optional) names files that
    must still exist for the task to count as finished.
    """
    rec = finished(task)
    if rec is not None:
        return TaskOutcome(task.key, task.label, "skipped", rec["result"], seconds=rec.get("seconds", 0.0),
                           worker=rec.get("worker", ""))
    identity = task.identity()  # before the run: inputs changed meanwhile make the next run redo it
    t0 = time.perf_counter()
    try:
        with _threads(task.threads):
            result = _resolve(task.function)(**task.params, progress=progress)
    except Exception as exc:  # noqa: BLE001 - isolate the task, report it with its input
        line = str(exc) if isinstance(exc, TorchtrackError) else f"{type(exc).__name__}: {exc}"
        return TaskOutcome(task.key, task.label, "failed", error=line, traceback=traceback.format_exc(),
                           seconds=time.perf_counter() - t0, worker=_worker())
    seconds = time.perf_counter() - t0
    rec = {"identity": identity, "key": task.key, "input": task.label, "result": result,
           "outputs": list(result.get("outputs", [])), "seconds": seconds, "worker": _worker()}
    atomic_write_text(task.record, json.dumps(rec, indent=1) + "\n")
    return TaskOutcome(task.key, task.label, "done", result, seconds=seconds, worker=rec["worker"])


class _threads:
    """``n`` torch threads and ``n`` faiss threads inside the block; both restored afterwards."""

    def __init__(self, n: int):
        self.n = max(int(n), 1)

    def __enter__(self):
        import torch

        self.before = torch.get_num_threads()
        torch.set_num_threads(self.n)
        _faiss_threads(self.n)
        return self

    def __exit__(self, *exc):
        import torch

        torch.set_num_threads(self.before)
        _faiss_threads(self.before)
        return False


def _faiss_threads(n: int) -> None:
    import sys

    if "faiss" in sys.modules:  # faiss is imported by the index module only; no import just for this
        from ..track.index import set_threads

        set_threads(n)


# ------------------------------------------------------------------------ executors
class LocalExecutor:
    """Runs the tasks one after the other in this process (the default)."""

    name = "local"

    def __init__(self, progress: bool = True):
        self.progress = progress
        self.startup_s = 0.0
        self.workers = 1

    def map(self, tasks: Sequence[Task], on_outcome: Callable[[TaskOutcome], None]) -> None:
        for t in tasks:
            on_outcome(execute_task(t, progress=self.progress))

    def close(self) -> None:
        pass


def import_ray():
    """The ``ray`` module, or a clear error naming the extra to install."""
    try:
        import ray
    except ImportError as exc:
        raise TorchtrackError("--executor ray needs Ray, which is not installed here: "
                              "pip install 'torchtrack[ray]' (or pip install 'ray>=2.9'); "
                              f"the default --executor local needs nothing ({exc})") from None
    return ray


class RayExecutor:
    """Runs the tasks as Ray tasks (one CPU each), :func:`execute_task` on the workers.

    address: an existing cluster ("auto", "ray://head:10001", ...) or None to start a local Ray
    with ``workers`` CPUs (default: all cores) on the first batch; an already initialised Ray is
    used as it is. workers also caps the tasks in flight. retries: how often Ray re-runs a task
    whose worker died (a task that raises is not retried). Ray is shut down by :meth:`close`
    only when this executor started it.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, retries: int = 1,
                 log_to_driver: bool = False):
        self.ray = import_ray()
        self.address, self.workers, self.retries = address, workers, retries
        self.log_to_driver = log_to_driver
        self.startup_s = 0.0
        self._owned = False

    def _start(self) -> None:
        ray = self.ray
        if ray.is_initialized():
            return
        t0 = time.perf_counter()
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": self.log_to_driver}
        if self.address is None:
            kw["num_cpus"] = self.workers or os.cpu_count() or 1
        else:
            kw["address"] = self.address
        try:
            ray.init(**kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise TorchtrackError(f"could not start or reach Ray (address {self.address or 'local'}): {exc}") from exc
        self._owned = True
        self.startup_s = time.perf_counter() - t0
        log.info("Ray %s in %.1f s: %s CPUs", "started" if self.address is None else f"at {self.address} joined",
                 self.startup_s, ray.cluster_resources().get("CPU"))

    def map(self, tasks: Sequence[Task], on_outcome: Callable[[TaskOutcome], None]) -> None:
        if not tasks:
            return
        self._start()
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=False)(execute_task)
        queue, pending = list(tasks), {}
        cap = self.workers or len(queue)
        while queue or pending:
            while queue and len(pending) < cap:
                t = queue.pop(0)
                pending[remote.remote(t)] = t
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                on_outcome(self._get(ref, pending.pop(ref)))

    def _get(self, ref, task: Task) -> TaskOutcome:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # a dead worker, a lost node, an unpicklable result
            first = (str(exc).strip().splitlines() or [""])[0]
            return TaskOutcome(task.key, task.label, "failed", error=f"{type(exc).__name__}: {first}",
                               traceback=str(exc))

    def close(self) -> None:
        if self._owned and self.ray.is_initialized():
            self.ray.shutdown()
        self._owned = False


def make_executor(kind: str = "local", address: str | None = None, workers: int | None = None,
                  progress: bool = True, retries: int = 1):
    """An executor by name: "local" (this process) or "ray" (see :class:`RayExecutor`)."""
    if kind == "local":
        return LocalExecutor(progress=progress)
    if kind == "ray":
        return RayExecutor(address=address, workers=workers, retries=retries)
    raise TorchtrackError(f"unknown executor {kind!r}; choose from {', '.join(EXECUTORS)}")


def run_tasks(executor, tasks: Iterable[Task], progress: bool = True, desc: str = "tasks") -> RunReport:
    """Run a batch: finished tasks are skipped in the driver (a local Ray is not even started when
    every task is finished), the rest go to ``executor``; outcomes come back in task order."""
    from tqdm.auto import tqdm

    tasks = list(tasks)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise TorchtrackError(f"task keys are not unique: {sorted(k for k in set(keys) if keys.count(k) > 1)}")
    t0 = time.perf_counter()
    outcomes: dict[str, TaskOutcome] = {}
    todo = []
    for t in tasks:
        rec = finished(t)
        if rec is None:
            todo.append(t)
        else:
            outcomes[t.key] = TaskOutcome(t.key, t.label, "skipped", rec["result"], seconds=rec.get("seconds", 0.0),
                                          worker=rec.get("worker", ""))
    bar = tqdm(total=len(todo), desc=desc, unit="task", disable=not progress or not todo)

    def done(o: TaskOutcome) -> None:
        outcomes[o.key] = o
        bar.update()
        if not o.ok:
            log.error("task failed: %s: %s", o.label, o.error)
            log.debug("%s", o.traceback)

    try:
        executor.map(todo, done)
    finally:
        bar.close()
    return RunReport(executor.name, [outcomes[k] for k in keys], time.perf_counter() - t0,
                     executor.startup_s, getattr(executor, "workers", None))


def add_executor_options(parser) -> None:
    """``--executor``, ``--ray-address`` and ``--workers`` on a subcommand's parser."""
    g = parser.add_argument_group("scale-out (torchtrack.scale)")
    g.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="run the tasks in this process (local, default) or on Ray (needs torchtrack[ray])")
    g.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="an existing Ray cluster ('auto', 'ray://head:10001'); default: start a local Ray")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="tasks at once on Ray (a local Ray gets N CPUs; default: all cores)")


class OptionsError(TorchtrackError):
    """Executor options that cannot work together (the CLI reports it as a usage error)."""


def executor_from_args(args, progress: bool = True):
    """The executor the options of :func:`add_executor_options` ask for."""
    if args.workers is not None and args.workers < 1:
        raise OptionsError(f"--workers must be >= 1, got {args.workers}")
    if args.workers is not None and args.executor == "local":
        raise OptionsError("--workers needs --executor ray (the local executor runs one task at a time)")
    if args.ray_address and args.executor != "ray":
        raise OptionsError("--ray-address needs --executor ray")
    return make_executor(args.executor, args.ray_address, args.workers, progress=progress)


def write_run_report(path: str | os.PathLike, report: RunReport, extra: Mapping[str, Any] | None = None) -> Path:
    """The batch's outcomes as JSON (atomically), with ``extra`` fields."""
    doc = {**report.to_dict(), **(extra or {})}
    return atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
