"""The benchmark's "ours-fit" builder: the body comes from fit_shape on the clip's calibration pair,
never from the ground truth, and the tracker tracks with that body."""

import torch

from torchtrack.evaluate import benchmark as bm
from torchtrack.evaluate.shape_error import shape_v2v_error
from torchtrack.track import builders


def test_ours_fit_fits_the_calibration_pair_and_tracks_with_it(tmp_path, monkeypatch, one_thread):
    import torchtrack.fit as fit

    cfg = bm.BenchmarkConfig.quick(difficulties=("D1",), seconds=0.3, surface_every=30, image_clips=0)
    calls = []
    real_fit = fit.fit_shape

    def spy(frames, camera, views=None, **kw):
        calls.append([torch.as_tensor(f).clone() for f in frames])
        return real_fit(frames, camera, views, **kw)

    monkeypatch.setattr(fit, "fit_shape", spy)
    builders._FITTED.clear()
    seen = {}

    def factory(clip):
        tracker = builders.fitted_builder(quick=True, db_size=300)(clip)
        seen.update(clip=clip, actor=tracker.actor, calib=clip.calibration_depth())
        return tracker

    run = bm.run_benchmark({"ours-fit": factory}, config=cfg, cache_dir=tmp_path, progress=False)
    assert len(calls) == 1 and len(calls[0]) == 2  # one fit, of the front and back calibration frames
    assert all(torch.equal(a, b) for a, b in zip(calls[0], seen["calib"]))
    clip, actor = seen["clip"], seen["actor"]
    truth = clip.actor.rest_vertices
    assert actor.source == "fit" and not torch.allclose(actor.rest_vertices, truth)  # its own body
    err = shape_v2v_error(clip.model, actor.rest_vertices, truth)
    assert 0.5e-3 < float(err.mean) < 8e-3  # a fitted body (bench two-view figure 4.45 mm), not the truth
    r = run.results[0]
    assert r.tracker == "ours-fit" and r.num_frames == 9 and r.lost_frames == 0
    assert float(r.joint.mean) < 0.01  # measured 4.9 mm (offset-normalised, 9 frames of D1)
