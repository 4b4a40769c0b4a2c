"""torchtrack: personalised full-body depth tracking in PyTorch.

Sub-packages, one per pipeline stage (see DESIGN.md): ``body`` (model,
skeleton, kinematics), ``sensor`` (cameras, renderer, noise, depth I/O),
``synth`` (motions, actors, datasets), ``fit`` (shape estimation), ``track``
(pose database and tracker), ``evaluate`` (metrics and benchmark).
"""

__version__ = "0.1.0"
