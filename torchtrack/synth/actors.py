"""Actors for synthetic data: the five benchmark bodies and seeded random bodies.

* Benchmark actors M1-M3 (male) and F1-F2 (female), as in the paper's dataset, are
  full rest meshes stored in the model file, held out of the PCA shape space.
* Random actors ``R<seed>`` draw every stored shape component (all of them, not only
  the 13 used for fitting) from N(0, 1) in units of its standard deviation, clipped
  to +-``clip``, so they carry detail a 13-component fit cannot reproduce.

Both are ground truth for synthetic benchmarks (``source="benchmark"``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from ..body import Actor
from ..errors import TorchtrackError

BENCHMARK_ACTORS: tuple[str, ...] = ("M1", "M2", "M3", "F1", "F2")
_RANDOM = re.compile(r"^R(\d+)$")


def benchmark_actor(model, name: str) -> Actor:
    """A held-out benchmark actor ("M1".."F2")."""
    if name not in model.actor_names:
        raise TorchtrackError(f"unknown benchmark actor {name!r}; the model holds {', '.join(model.actor_names)}")
    return Actor.benchmark(model, name)


def benchmark_actors(model) -> list[Actor]:
    """All benchmark actors of the model, in its order."""
    return [Actor.benchmark(model, n) for n in model.actor_names]


def random_shape(model, seed: int, clip: float = 2.5, scale: float = 1.0) -> torch.Tensor:
    """Shape coefficients (S,) over all of the model's S components, seeded: N(0, scale^2) clipped to +-clip."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    z = np.clip(rng.standard_normal(model.num_components) * scale, -clip, clip)
    return torch.as_tensor(z, dtype=model.template.dtype, device=model.template.device)


def random_actor(model, seed: int, clip: float = 2.5, scale: float = 1.0) -> Actor:
    """Random actor ``R<seed>`` with all stored shape components; load the model with all of them
    (``BodyModel.load()`` without ``num_components``) for the full detail."""
    return Actor.from_shape(model, random_shape(model, seed, clip, scale), f"R{int(seed)}", source="benchmark")


def actor_by_name(model, name: str) -> Actor:
    """"M1".."F2" (benchmark), "R<seed>" (random), "mean", or a path to an ``.actor.npz`` file."""
    if name in model.actor_names:
        return Actor.benchmark(model, name)
    m = _RANDOM.match(name)
    if m:
        return random_actor(model, int(m.group(1)))
    if name == "mean":
        return Actor.mean(model)
    if name.endswith(".npz") or Path(name).exists():
        return Actor.load(name, model)
    raise TorchtrackError(f"unknown actor {name!r}: use one of {', '.join(model.actor_names)}, "
                          "R<seed> (random body), mean, or an .actor.npz file")


def actor_height(actor: Actor) -> float:
    """Standing height (metres) of the actor's rest mesh: its vertical extent."""
    z = actor.rest_vertices[:, 2]
    return float(z.max() - z.min())
