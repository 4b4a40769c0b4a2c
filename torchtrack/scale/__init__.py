"""Scale-out: the benchmark, database builds and batch tracking as tasks on an executor.

* :mod:`.executor`: :class:`Task` (a function name, paths and numbers), :func:`execute_task`
  (what every executor runs), the ``local`` and ``ray`` executors, :func:`run_tasks`.
* :mod:`.benchmark_tasks`: one task per benchmark clip; the report does not depend on the executor.
* :mod:`.database_tasks`: one pose-database build per actor.
* :mod:`.probe`: trivial tasks that measure an executor's overhead and exercise failures.

Batch tracking (``torchtrack track-many``) builds its tasks in the CLI, whose ``track`` logic
each task calls.
"""

from .executor import (
    EXECUTORS,
    LocalExecutor,
    RayExecutor,
    RunReport,
    Task,
    TaskOutcome,
    execute_task,
    import_ray,
    make_executor,
    run_tasks,
)

__all__ = ["EXECUTORS", "LocalExecutor", "RayExecutor", "RunReport", "Task", "TaskOutcome", "execute_task",
           "import_ray", "make_executor", "run_tasks"]
