"""faiss index vs the brute-force torch twin; serialisation; the thinning index."""

import numpy as np
import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.track.index import FeatureIndex, brute_force_knn

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture()
def data(gen):
    return torch.randn(3000, 15, generator=gen), torch.randn(40, 15, generator=gen)


def test_flat_index_equals_brute_force(data):
    x, q = data
    got = FeatureIndex.build(x, "flat").search(q, 16)
    ref = brute_force_knn(x, q, 16)
    assert got.indices.dtype == torch.int64
    assert torch.equal(got.indices, ref.indices)
    torch.testing.assert_close(got.sq_distances.double(), ref.sq_distances, rtol=1e-4, atol=1e-4)


def test_hnsw_recall_and_serialisation(data):
    x, q = data
    index = FeatureIndex.build(x, "hnsw")
    exact = brute_force_knn(x, q, 8).indices
    approx = index.search(q, 8).indices
    recall = np.mean([len(set(a.tolist()) & set(b.tolist())) / 8 for a, b in zip(exact, approx)])
    assert recall > 0.9
    again = FeatureIndex.from_bytes(index.to_bytes(), "hnsw")
    assert torch.equal(again.search(q, 8).indices, approx)


def test_ivf_thinning_index_finds_close_neighbours(gen):
    x = torch.randn(20000, 8, generator=gen)
    index = FeatureIndex.empty_for(x)
    assert index.kind == "ivf"
    index.add(x)
    q = x[:200] + 1e-3
    assert (index.search(q, 1).indices[:, 0] == torch.arange(200)).float().mean() > 0.95


def test_bad_queries_are_refused(data):
    x, q = data
    index = FeatureIndex.build(x)
    with pytest.raises(TorchtrackError, match="queries must be"):
        index.search(q[:, :10], 4)
    with pytest.raises(TorchtrackError, match="index kind"):
        FeatureIndex.build(x, "lsh")
