"""Nearest-neighbour index over pose features: the only module that imports faiss.

The boundary is float32, C-contiguous arrays and int64 ids. ``kind="flat"`` is the
exact ``IndexFlatL2`` (builds instantly, rebuilt from the stored features at load);
``kind="hnsw"`` is an approximate ``IndexHNSWFlat`` (faster queries, seconds to
build), serialised to a uint8 array so that loading does not rebuild it.
Distances are squared Euclidean, as faiss returns them.

Shapes: N indexed vectors, D dimension, Q queries, k neighbours.
"""

from __future__ import annotations

from typing import NamedTuple

import faiss
import numpy as np
import torch

from ..errors import TorchtrackError

__all__ = ["FeatureIndex", "Neighbours", "INDEX_KINDS", "HNSW_M", "HNSW_EF_CONSTRUCTION", "brute_force_knn",
           "set_threads"]

INDEX_KINDS = ("flat", "hnsw")
#: HNSW graph parameters. Measured on a 50,000-pose database (one thread, ef_search 64, against
#: the exact index; 1,000 queries = stored features plus 2 / 5 / 10 cm noise per coordinate):
#: M 32 / efConstruction 40 builds the 15-D feature index in 2.6-2.7 s and the 32-D descriptor
#: projection index in 3.0-3.3 s, against 3.0-3.6 s and 4.3-4.6 s for the former 32 / 80, at a
#: higher recall (k = 8: 0.999 / 0.998 / 0.992 against 0.997 / 0.995 / 0.981; k = 32: 0.997 /
#: 0.997 / 0.992 against 0.993 / 0.992 / 0.980; descriptors k = 64: 0.994-0.995 against 0.989-0.990)
#: and the same single-query time (0.03-0.08 ms, load-dominated). 24 / 40 was faster still
#: (2.2 s and 2.3-2.8 s) at recall between the two.
HNSW_M = 32
HNSW_EF_CONSTRUCTION = 40


class Neighbours(NamedTuple):
    """indices (Q, k) int64 into the indexed rows (-1 where fewer than k exist);
    sq_distances (Q, k) float32 squared Euclidean distances, ascending."""

    indices: torch.Tensor
    sq_distances: torch.Tensor


def _f32(x) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return np.ascontiguousarray(a, dtype=np.float32)


class FeatureIndex:
    """A faiss index over features (N, D)."""

    def __init__(self, index, kind: str, keep_alive=None):
        self._index, self.kind = index, kind
        self._keep_alive = keep_alive  # an IVF index's quantiser must outlive it

    @classmethod
    def empty_for(cls, sample, min_ivf_rows: int = 8192, nprobe: int = 4) -> "FeatureIndex":
        """An empty index for vectors like sample (N, D), to be filled with :meth:`add`:
        exact for small N, else an inverted file (IVF, ``nprobe`` cells searched) trained on
        a deterministic subset of the sample (approximate: near neighbours across cell
        borders can be missed; used for thinning, never for lookups)."""
        x = _f32(sample)
        d = x.shape[1]
        if x.shape[0] < min_ivf_rows:
            return cls(faiss.IndexFlatL2(d), "flat")
        nlist = int(min(512, x.shape[0] // 64))
        rows = np.random.default_rng(0).permutation(x.shape[0])[:40 * nlist]
        quantiser = faiss.IndexFlatL2(d)
        ivf = faiss.IndexIVFFlat(quantiser, d, nlist)
        ivf.cp.seed = 1234
        ivf.train(np.ascontiguousarray(x[np.sort(rows)]))
        ivf.nprobe = nprobe
        return cls(ivf, "ivf", quantiser)

    @classmethod
    def build(cls, features, kind: str = "flat", hnsw_m: int = HNSW_M, ef_construction: int = HNSW_EF_CONSTRUCTION,
              ef_search: int = 64) -> "FeatureIndex":
        """Index features (N, D) (tensor or array, any float dtype); ``hnsw_m`` links per node and
        ``ef_construction`` the build's search breadth (see :data:`HNSW_M`) for ``kind="hnsw"``."""
        if kind not in INDEX_KINDS:
            raise TorchtrackError(f"index kind must be one of {INDEX_KINDS}, got {kind!r}")
        x = _f32(features)
        if x.ndim != 2 or x.shape[0] == 0:
            raise TorchtrackError(f"features to index must be a non-empty (N, D) array, got {x.shape}")
        if kind == "flat":
            index = faiss.IndexFlatL2(x.shape[1])
        else:
            index = faiss.IndexHNSWFlat(x.shape[1], hnsw_m)
            index.hnsw.efConstruction = ef_construction
            index.hnsw.efSearch = ef_search
        index.add(x)
        return cls(index, kind)

    def add(self, features) -> None:
        """Append features (M, D); their ids continue after the current rows."""
        self._index.add(_f32(features))

    @property
    def size(self) -> int:
        return int(self._index.ntotal)

    @property
    def dim(self) -> int:
        return int(self._index.d)

    def search(self, queries, k: int) -> Neighbours:
        """k nearest rows of queries (Q, D); outputs on the queries' device if a tensor."""
        q = _f32(queries)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise TorchtrackError(f"queries must be (Q, {self.dim}), got {q.shape}")
        if k < 1:
            raise TorchtrackError(f"k must be at least 1, got {k}")
        d, i = self._index.search(q, int(k))
        dev = queries.device if isinstance(queries, torch.Tensor) else None
        return Neighbours(torch.from_numpy(i.astype(np.int64)).to(dev), torch.from_numpy(d).to(dev))

    def to_bytes(self) -> np.ndarray:
        """The serialised index as a uint8 array (for npz storage)."""
        return np.asarray(faiss.serialize_index(self._index), dtype=np.uint8)

    @classmethod
    def from_bytes(cls, data: np.ndarray, kind: str) -> "FeatureIndex":
        return cls(faiss.deserialize_index(np.ascontiguousarray(data, dtype=np.uint8)), kind)

    def set_ef_search(self, ef: int) -> None:
        """HNSW search breadth (recall/speed trade-off); ignored for flat indices."""
        if self.kind == "hnsw":
            self._index.hnsw.efSearch = int(ef)


def set_threads(n: int) -> None:
    """Number of OpenMP threads faiss uses (benchmarks set it with torch's)."""
    faiss.omp_set_num_threads(int(n))


def brute_force_knn(features: torch.Tensor, queries: torch.Tensor, k: int) -> Neighbours:
    """Exact k nearest neighbours by torch (the slow twin of :class:`FeatureIndex`):
    features (N, D), queries (Q, D) -> Neighbours (Q, k), squared distances in float64."""
    d = torch.cdist(queries.double(), features.double()) ** 2
    vals, idx = torch.topk(d, k, dim=1, largest=False)
    return Neighbours(idx, vals)
