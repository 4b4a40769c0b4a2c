"""Actors: a person's rest-pose body, saved as a versioned, pickle-free actor file.

An actor file (``.actor.npz``) holds the rest vertices (P, 3) and, when the body
came from shape estimation, its shape coefficients (S,) in units of the PCA
standard deviations. The body-model checksum ties it to the model it was made
with; loading refuses a file made for another model.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import DataFileError
from ..io_utils import load_npz_checked, save_npz_checked

ACTOR_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Actor:
    """A body to track: name, rest vertices (P, 3), optional shape (S,), provenance."""

    name: str
    rest_vertices: torch.Tensor
    shape: torch.Tensor | None = None
    source: str = "fit"  # "fit", "benchmark" (ground truth), "mean" (un-personalised), "projected"
    model_checksum: str = ""

    @classmethod
    def from_shape(cls, model, shape: torch.Tensor, name: str, source: str = "fit") -> "Actor":
        """Actor of shape coefficients (S,) under ``model``."""
        shape = shape.detach().reshape(1, -1).to(model.template)
        return cls(name, model.rest_vertices(shape)[0], shape[0], source, model.model_checksum)

    @classmethod
    def mean(cls, model) -> "Actor":
        """The un-personalised mean body (for the Baak-style baseline)."""
        return cls.from_shape(model, torch.zeros(1, model.num_components), "mean", "mean")

    @classmethod
    def benchmark(cls, model, name: str) -> "Actor":
        """A held-out benchmark actor (ground-truth rest mesh, outside the shape span)."""
        return cls(name, model.actor_vertices(name), None, "benchmark", model.model_checksum)

    @classmethod
    def from_spec(cls, model, spec: str | os.PathLike) -> "Actor":
        """An actor file (.actor.npz), a benchmark actor name (M1..F2) or "mean": what the CLI's
        ``--actor`` and ``build-db ACTOR`` take."""
        from ..errors import TorchtrackError

        if str(spec) == "mean":
            return cls.mean(model)
        if str(spec) in getattr(model, "actor_names", ()) and not Path(spec).exists():
            return cls.benchmark(model, str(spec))
        if not Path(spec).exists():
            raise TorchtrackError(f"actor file {spec} not found (or give a benchmark actor name: "
                                  f"{', '.join(getattr(model, 'actor_names', ()))}, or 'mean')")
        return cls.load(spec, model)

    def save(self, path: str | os.PathLike) -> Path:
        arrays = {"format_version": np.array(ACTOR_FORMAT_VERSION), "name": np.array(self.name),
                  "source": np.array(self.source), "model_checksum": np.array(self.model_checksum),
                  "rest_vertices": self.rest_vertices.detach().cpu().float().numpy()}
        if self.shape is not None:
            arrays["shape"] = self.shape.detach().cpu().float().numpy()
        return save_npz_checked(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, model=None) -> "Actor":
        """Load an actor file; with ``model``, refuse one made for a different body model."""
        a = load_npz_checked(path, {"rest_vertices": 2, "format_version": 0, "name": 0, "source": 0},
                             what="actor file")
        if not np.issubdtype(a["format_version"].dtype, np.integer):
            raise DataFileError(path, f"actor file format_version has dtype {a['format_version'].dtype}, "
                                      "expected an integer")
        if int(a["format_version"]) != ACTOR_FORMAT_VERSION:
            raise DataFileError(path, f"actor file version {int(a['format_version'])}, "
                                      f"this torchtrack reads {ACTOR_FORMAT_VERSION}")
        _check_arrays(path, a)
        checksum = str(a.get("model_checksum", ""))
        if model is not None:
            if a["rest_vertices"].shape != tuple(model.template.shape):
                raise DataFileError(path, f"actor has {a['rest_vertices'].shape[0]} vertices, "
                                          f"the body model {model.num_vertices}")
            if checksum and model.model_checksum and checksum != model.model_checksum:
                raise DataFileError(path, "actor was made with a different body model "
                                          f"({checksum[:12]}..., loaded model {model.model_checksum[:12]}...)")
        shape = torch.from_numpy(a["shape"].astype(np.float32)) if "shape" in a else None
        return cls(str(a["name"]), torch.from_numpy(a["rest_vertices"].astype(np.float32)), shape, str(a["source"]),
                   checksum)


#: A rest body outside this height range (metres) is not a person in metres.
_HEIGHT_RANGE_M = (0.5, 2.8)


def _check_arrays(path, a: dict) -> None:
    """Clear errors for an actor file's arrays: text fields, dtypes, shapes, finite metres."""
    for key in ("name", "source", "model_checksum"):
        if key in a and a[key].dtype.kind != "U":
            raise DataFileError(path, f"actor file field {key!r} must be text, got dtype {a[key].dtype}")
    if not str(a["name"]).strip():
        raise DataFileError(path, "actor file has an empty name")
    v = a["rest_vertices"]
    if not np.issubdtype(v.dtype, np.floating) or v.shape[1:] != (3,) or v.shape[0] < 4:
        raise DataFileError(path, f"actor rest_vertices is {v.dtype} {v.shape}, expected float (P, 3)")
    if not np.isfinite(v).all():
        raise DataFileError(path, f"actor rest_vertices holds {int((~np.isfinite(v)).sum())} NaN/inf values")
    height = float(v[:, 2].max() - v[:, 2].min())
    if not _HEIGHT_RANGE_M[0] <= height <= _HEIGHT_RANGE_M[1]:
        raise DataFileError(path, f"actor body is {height:.3g} m tall (z extent); rest vertices must be metres, "
                                  f"z up, a person between {_HEIGHT_RANGE_M[0]} and {_HEIGHT_RANGE_M[1]} m")
    if "shape" in a:
        sh = a["shape"]
        if not np.issubdtype(sh.dtype, np.floating) or sh.ndim != 1 or not np.isfinite(sh).all():
            raise DataFileError(path, f"actor shape must be finite floats (S,), got {sh.dtype} {sh.shape}")
