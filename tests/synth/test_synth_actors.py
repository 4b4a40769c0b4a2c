import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.synth import actors


def test_benchmark_actors(body_model):
    found = actors.benchmark_actors(body_model)
    assert [a.name for a in found] == list(actors.BENCHMARK_ACTORS)
    for a in found:
        assert a.source == "benchmark" and a.shape is None
        assert torch.equal(a.rest_vertices, body_model.actor_vertices(a.name))
        assert 1.5 < actors.actor_height(a) < 2.0
    with pytest.raises(TorchtrackError, match="unknown benchmark actor"):
        actors.benchmark_actor(body_model, "M9")


def test_random_actor_uses_all_components(body_model):
    a, b, c = (actors.random_actor(body_model, s) for s in (7, 7, 8))
    assert a.name == "R7" and a.source == "benchmark"
    assert torch.equal(a.rest_vertices, b.rest_vertices) and not torch.equal(a.rest_vertices, c.rest_vertices)
    S = body_model.num_components
    assert S > 13 and a.shape.shape == (S,) and float(a.shape.abs().max()) <= 2.5
    # the body is exactly its shape under the full basis ...
    torch.testing.assert_close(body_model.rest_vertices(a.shape[None])[0], a.rest_vertices)
    # ... and carries detail that the 13 fitting components cannot reproduce
    coef = body_model.project_shape(a.rest_vertices[None], 13)
    residual = (body_model.rest_vertices(coef)[0] - a.rest_vertices).norm(dim=-1)
    tail = (body_model.rest_vertices(torch.cat([torch.zeros(13), a.shape[13:]])[None])[0]
            - body_model.template).norm(dim=-1)
    assert float(residual.mean()) > 1e-4 and float(tail.max()) > 1e-3
    assert 1.3 < actors.actor_height(a) < 2.1


def test_actor_by_name(tmp_path, body_model):
    assert actors.actor_by_name(body_model, "F1").name == "F1"
    assert actors.actor_by_name(body_model, "R3").name == "R3"
    assert actors.actor_by_name(body_model, "mean").source == "mean"
    path = actors.random_actor(body_model, 2).save(tmp_path / "r2.actor.npz")
    loaded = actors.actor_by_name(body_model, str(path))
    assert loaded.name == "R2"
    with pytest.raises(TorchtrackError, match="unknown actor 'X1'"):
        actors.actor_by_name(body_model, "X1")
