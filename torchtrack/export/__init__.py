"""Exports of tracking results: glTF, standard joint sets, per-joint confidence, smoothing."""
