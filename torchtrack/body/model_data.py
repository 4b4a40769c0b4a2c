"""The body-model artifact (``models/body_model.npz``): format, writer and checked loader.

Arrays (P vertices, F faces, J = 51 joints, S >= 40 shape components,
K skin influences per vertex, R regressor vertices per joint, A actors):

=========================  ===========  ========  ===============================================
name                       shape        dtype     meaning
=========================  ===========  ========  ===============================================
format_version             ()           int64     :data:`FORMAT_VERSION`
template                   (P, 3)       float32   mean rest-pose vertices, metres, world frame
faces                      (F, 3)       int32     triangles, counter-clockwise seen from outside
shape_basis                (S, P, 3)    float32   orthonormal PCA directions of vertex offsets
shape_std                  (S,)         float32   standard deviation of each component, metres
skin_joints                (P, K)       int32     joint index of each skin influence
skin_weights               (P, K)       float32   its weight; rows sum to 1
regressor_vertices         (J, R)       int32     vertices whose combination is the rest joint
regressor_weights          (J, R)       float32   their weights; rows sum to 1
joint_names                (J,)         <U       must equal skeleton.JOINT_NAMES
joint_parents              (J,)         int32    must equal skeleton.JOINT_PARENTS
actor_names                (A,)         <U       "M1".."M3", "F1", "F2"
actor_sex                  (A,)         <U       "male" / "female"
actor_vertices             (A, P, 3)    float32   held-out rest-pose bodies, not in the PCA sample
=========================  ===========  ========  ===============================================

A shape vector ``phi`` (B, S) is in units of standard deviations: rest vertices
are ``template + sum_i phi_i * shape_std_i * shape_basis_i`` (paper Eq. 1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataFileError
from ..io_utils import load_npz_checked, save_npz_checked
from .skeleton import JOINT_NAMES, JOINT_PARENTS

FORMAT_VERSION = 1
NUM_VERTICES = 6449
MIN_COMPONENTS = 40
DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[2] / "models" / "body_model.npz"

_REQUIRED_NDIM = {
    "format_version": 0, "template": 2, "faces": 2, "shape_basis": 3, "shape_std": 1,
    "skin_joints": 2, "skin_weights": 2, "regressor_vertices": 2, "regressor_weights": 2,
    "joint_names": 1, "joint_parents": 1, "actor_names": 1, "actor_sex": 1, "actor_vertices": 3,
}


@dataclass(frozen=True)
class BodyModelData:
    """The artifact's arrays, validated (see module docstring for shapes)."""

    template: np.ndarray
    faces: np.ndarray
    shape_basis: np.ndarray
    shape_std: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    regressor_vertices: np.ndarray
    regressor_weights: np.ndarray
    actor_names: tuple[str, ...]
    actor_sex: tuple[str, ...]
    actor_vertices: np.ndarray
    path: str = ""
    checksum: str = ""

    @property
    def num_components(self) -> int:
        return int(self.shape_basis.shape[0])


def model_path() -> Path:
    """The artifact path: ``$TORCHTRACK_MODEL`` if set, else ``models/body_model.npz``."""
    return Path(os.environ.get("TORCHTRACK_MODEL", DEFAULT_MODEL_PATH))


def save_body_model_data(path: str | os.PathLike, data: dict[str, np.ndarray]) -> Path:
    """Validate and write the artifact atomically (adds format version and checksum)."""
    arrays = {k: np.asarray(v) for k, v in data.items()}
    arrays["format_version"] = np.array(FORMAT_VERSION, dtype=np.int64)
    arrays["joint_names"] = np.array(JOINT_NAMES)
    arrays["joint_parents"] = np.array(JOINT_PARENTS, dtype=np.int32)
    _validate(arrays, Path(path))
    return save_npz_checked(path, arrays)


def load_body_model_data(path: str | os.PathLike | None = None) -> BodyModelData:
    """Load and check the artifact; every problem raises :class:`DataFileError` naming the file."""
    path = Path(path) if path is not None else model_path()
    arrays = load_npz_checked(path, _REQUIRED_NDIM, what="body model")
    _validate(arrays, path)
    return BodyModelData(
        template=arrays["template"], faces=arrays["faces"], shape_basis=arrays["shape_basis"],
        shape_std=arrays["shape_std"], skin_joints=arrays["skin_joints"],
        skin_weights=arrays["skin_weights"], regressor_vertices=arrays["regressor_vertices"],
        regressor_weights=arrays["regressor_weights"],
        actor_names=tuple(str(a) for a in arrays["actor_names"]),
        actor_sex=tuple(str(a) for a in arrays["actor_sex"]),
        actor_vertices=arrays["actor_vertices"], path=str(path),
        checksum=str(arrays["checksum_sha256"]) if "checksum_sha256" in arrays else "",
    )


def _validate(a: dict[str, np.ndarray], path: Path) -> None:
    def fail(problem: str):
        raise DataFileError(path, f"body model: {problem}")

    for key, ndim in _REQUIRED_NDIM.items():
        if key not in a:
            fail(f"missing array {key!r}")
        if a[key].ndim != ndim:
            fail(f"array {key!r} has {a[key].ndim} dims, expected {ndim}")
    if int(a["format_version"]) != FORMAT_VERSION:
        fail(f"format version {int(a['format_version'])}, this torchtrack reads {FORMAT_VERSION}")
    P = a["template"].shape[0]
    J = len(JOINT_NAMES)
    checks = [
        (P == NUM_VERTICES, f"template has {P} vertices, expected {NUM_VERTICES}"),
        (a["template"].shape[1] == 3, "template must be (P, 3)"),
        (a["faces"].shape[1] == 3 and int(a["faces"].min()) >= 0 and int(a["faces"].max()) < P,
         "faces must be (F, 3) with indices into the template"),
        (a["shape_basis"].shape[1:] == (P, 3), "shape_basis must be (S, P, 3)"),
        (a["shape_basis"].shape[0] >= MIN_COMPONENTS, f"fewer than {MIN_COMPONENTS} shape components"),
        (a["shape_std"].shape == (a["shape_basis"].shape[0],), "shape_std must be (S,)"),
        (a["skin_joints"].shape == a["skin_weights"].shape and a["skin_joints"].shape[0] == P,
         "skin_joints and skin_weights must both be (P, K)"),
        (int(a["skin_joints"].min()) >= 0 and int(a["skin_joints"].max()) < J, "skin joint index out of range"),
        (np.allclose(a["skin_weights"].sum(1), 1.0, atol=1e-4), "skin weights do not sum to 1"),
        (a["regressor_vertices"].shape == a["regressor_weights"].shape and a["regressor_vertices"].shape[0] == J,
         "regressor arrays must both be (J, R)"),
        (np.allclose(a["regressor_weights"].sum(1), 1.0, atol=1e-4), "regressor rows do not sum to 1"),
        (tuple(str(n) for n in a["joint_names"]) == JOINT_NAMES, "joint names differ from the skeleton"),
        (tuple(int(p) for p in a["joint_parents"]) == JOINT_PARENTS, "joint parents differ from the skeleton"),
        (a["actor_vertices"].shape[1:] == (P, 3), "actor_vertices must be (A, P, 3)"),
        (len(a["actor_names"]) == len(a["actor_sex"]) == a["actor_vertices"].shape[0], "actor arrays disagree"),
    ]
    for ok, problem in checks:
        if not ok:
            fail(problem)
    for key in ("template", "shape_basis", "shape_std", "skin_weights", "regressor_weights", "actor_vertices"):
        if not np.isfinite(a[key]).all():
            fail(f"array {key!r} holds NaN or inf")
