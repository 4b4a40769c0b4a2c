"""Pose-database builds as tasks: one task per actor (``torchtrack build-db A B C --out DIR``).

A task gets the actor (an ``.actor.npz`` path, a benchmark actor name or "mean"), the database
file to write and the build settings; it loads the body model itself, builds the database on
one torch and one faiss thread and saves it (atomically, :meth:`PoseDatabase.save`). Its record
(``.<db file>.task.json`` beside the database) holds the settings and the size and modification
time of the actor file, BVH files and body model: re-running skips an actor whose database was
built from the same inputs (``force`` rebuilds).
"""

from __future__ import annotations

import functools
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import TorchtrackError
from .executor import Task

TASK_FUNCTION = "torchtrack.scale.database_tasks:database_task"


@dataclass(frozen=True)
class DatabaseSettings:
    """How every database of a batch is built (the options of ``torchtrack build-db``)."""

    #: number of poses
    size: int = 50_000
    #: motion and sampler seed
    seed: int = 0
    #: "cpu" or "cuda": where the features are computed
    device: str = "cpu"
    #: feature frame: "view" (camera heading) or "root" (yaw-invariant)
    frame: str = "view"
    #: faiss index: "hnsw" or "flat"
    index: str = "hnsw"
    #: BVH motion files to add
    bvh: tuple[str, ...] = ()
    #: thinning distance, RMS over nine joints, metres
    min_distance: float = 0.01
    #: seconds of motion-library take 1 per difficulty class
    library_seconds: float = 180.0
    #: include the shipped real-motion (CMU) pose set
    mocap: bool = True
    #: CMU subjects of the shipped pose set to leave out
    exclude_subjects: tuple[int, ...] = ()
    #: body model file (None: the packaged model)
    model: str | None = None


def actor_stem(spec: str) -> str:
    """The file-name stem of an actor spec: "runs/me.actor.npz" -> "me", "M1" -> "M1"."""
    name = Path(spec).name
    name = re.sub(r"(\.actor)?\.npz$", "", name)
    return name or "actor"


def database_paths(actors: Sequence[str], out: str | Path) -> list[Path]:
    """The database file of each actor: ``out`` itself for one actor named like a file
    (``*.npz``), else ``out/<actor stem>.posedb.npz``; clashing names are an error."""
    out = Path(out)
    if len(actors) == 1 and out.suffix == ".npz":
        return [out]
    if out.suffix == ".npz":
        raise TorchtrackError(f"--out {out}: several actors need an output folder, not a file")
    paths = [out / f"{actor_stem(a)}.posedb.npz" for a in actors]
    seen = [p for p in paths if paths.count(p) > 1]
    if seen:
        raise TorchtrackError(f"actors {', '.join(a for a, p in zip(actors, paths) if p in seen)} would write the "
                              f"same database file {seen[0]}; give them distinct file names")
    return paths


def _model_file(settings: DatabaseSettings) -> str:
    from ..body.model_data import model_path

    return str(settings.model or model_path())


def database_tasks(actors: Sequence[str], out: str | Path, settings: DatabaseSettings,
                   force: bool = False, threads: int = 1) -> list[Task]:
    """One task per actor, in order, each on ``threads`` torch and faiss threads; ``force``
    removes the earlier records (all rebuilt)."""
    tasks = []
    for actor, path in zip(actors, database_paths(actors, out)):
        record = path.parent / f".{path.name}.task.json"
        if force:
            record.unlink(missing_ok=True)
        inputs = [a for a in (actor,) if Path(a).exists()] + [str(Path(b)) for b in settings.bvh]
        params = {"actor": actor, "out": str(path.resolve()),
                  **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()}}
        tasks.append(Task(f"db_{actor_stem(actor)}", TASK_FUNCTION, params, str(record),
                          f"database of actor {actor} -> {path}", inputs=(*inputs, _model_file(settings)),
                          threads=threads))
    return tasks


@functools.lru_cache(maxsize=2)
def _load_model(path: str | None):
    from ..body import BodyModel

    return BodyModel.load(path)


def database_task(actor: str, out: str, size: int, seed: int, device: str, frame: str, index: str,
                  bvh: Sequence[str], min_distance: float, library_seconds: float, mocap: bool,
                  exclude_subjects: Sequence[int], model: str | None = None,
                  progress: bool = False) -> dict:
    """Build and save the pose database of one actor; returns what ``build-db`` prints."""
    import torch

    from ..body import Actor
    from ..track.database import PoseDatabase
    from ..track.index import set_threads

    set_threads(torch.get_num_threads())  # the task's threads (execute_task sets torch's): the HNSW build
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TorchtrackError(f"--device {device}: CUDA is not available on this worker")
    body_model = _load_model(model)
    body = Actor.from_spec(body_model, actor)
    t0 = time.perf_counter()
    db = PoseDatabase.build(body_model, body, size=size, seed=seed, device=device, frame=frame, index=index,
                            bvh=list(bvh), min_distance=min_distance, library_seconds=library_seconds, mocap=mocap,
                            exclude_subjects=list(exclude_subjects), progress=progress)
    path = db.save(out)
    return {"actor": body.name, "path": str(path), "size": int(db.size), "sources": dict(db.config["sources"]),
            "feature_dim": int(db.features.shape[1]), "index": db.index_kind, "build_s": time.perf_counter() - t0,
            "pose_set_s": float(db.config["pose_set_s"]), "features_s": float(db.config["features_s"]),
            "outputs": [str(path)]}
