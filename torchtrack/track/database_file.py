"""Checks of a pose-database file on load (:meth:`.database.PoseDatabase.load`): every array
present, of the right dtype and shape, one row per pose, finite, the feature vertices inside
the body model, the config JSON and the stored faiss indexes readable. Each problem is a
:class:`~torchtrack.errors.DataFileError` naming the file."""

from __future__ import annotations

import json

import numpy as np

from ..body import skeleton as sk
from ..errors import DataFileError
from .index import FeatureIndex


#: Arrays of a database file and their number of dimensions.
DB_NDIM = {"format_version": 0, "feature_version": 0, "poses": 2, "features": 2, "origins": 2, "frame_yaw": 1,
            "lift": 1, "source": 1, "vertex_ids": 1, "weights": 1, "rest_root": 1, "actor_name": 0,
            "actor_checksum": 0, "model_checksum": 0, "frame": 0, "index_kind": 0, "config_json": 0}
_DB_TEXT = ("actor_name", "actor_checksum", "model_checksum", "frame", "index_kind", "config_json")
#: Per-pose arrays: trailing shape (None: any) and whether floats (else integers).
_DB_ROWS = {"poses": ((sk.NUM_DOF,), True), "features": ((None,), True), "origins": ((3,), True),
            "frame_yaw": ((), True), "lift": ((), True), "source": ((), False), "descriptors": ((None,), False)}


def check_db_arrays(path, a: dict, model) -> None:
    """Clear errors for a database file's arrays: text fields, dtypes, one row per pose in
    every per-pose array, finite values, feature vertices inside the body model."""
    for key in _DB_TEXT:
        if a[key].dtype.kind != "U":
            raise DataFileError(path, f"pose database field {key!r} must be text, got dtype {a[key].dtype}")
    for key in ("format_version", "feature_version", "descriptor_version"):
        if key in a and not np.issubdtype(a[key].dtype, np.integer):
            raise DataFileError(path, f"pose database {key} has dtype {a[key].dtype}, expected an integer")
    n = a["poses"].shape[0]
    if n == 0:
        raise DataFileError(path, "pose database holds no poses")
    for key, (tail, is_float) in _DB_ROWS.items():
        if key not in a:
            continue
        x = a[key]
        ok_type = np.issubdtype(x.dtype, np.floating if is_float else np.integer)
        shape_ok = x.ndim == 1 + len(tail) and x.shape[0] == n and all(t is None or t == s
                                                                        for t, s in zip(tail, x.shape[1:]))
        if not ok_type or not shape_ok:
            want = "(" + ", ".join(["N"] + ["D" if t is None else str(t) for t in tail]) + ")"
            raise DataFileError(path, f"pose database {key} is {x.dtype} {x.shape}, expected "
                                      f"{'float' if is_float else 'integer'} {want} with N = {n} poses")
        if is_float and not np.isfinite(x).all():
            raise DataFileError(path, f"pose database {key} holds {int((~np.isfinite(x)).sum())} NaN/inf values")
    ids, nv = a["vertex_ids"], getattr(model, "num_vertices", None)
    if (not np.issubdtype(ids.dtype, np.integer) or ids.min(initial=0) < 0
            or (nv is not None and ids.max(initial=0) >= nv)):
        raise DataFileError(path, f"pose database vertex_ids must be vertex indices of the body model (< {nv})")
    for key, size in (("weights", ids.shape[0]), ("rest_root", 3)):
        x = a[key]
        if x.shape != (size,) or not np.issubdtype(x.dtype, np.floating) or not np.isfinite(x).all():
            raise DataFileError(path, f"pose database {key} must be finite floats ({size},), got {x.dtype} {x.shape}")


def db_config(path, a: dict) -> dict:
    try:
        config = json.loads(str(a["config_json"]))
    except json.JSONDecodeError as exc:
        raise DataFileError(path, f"pose database config_json is not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise DataFileError(path, "pose database config_json must hold a JSON object")
    return config


def index_from_bytes(path, data: np.ndarray, kind: str, size: int) -> FeatureIndex:
    """A stored faiss index, checked to hold one entry per pose."""
    try:
        index = FeatureIndex.from_bytes(data, kind)
    except Exception as exc:  # faiss raises RuntimeError (and others) for corrupt bytes
        raise DataFileError(path, f"pose database holds a corrupt {kind} index ({type(exc).__name__}: {exc})") from None
    if index.size != size:
        raise DataFileError(path, f"pose database {kind} index holds {index.size} entries for {size} poses")
    return index

