"""``with_overrides``: "field=value" edits of the frozen tracker config, and ``best_of_stream``."""

import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.track.fusion import best_of_stream
from torchtrack.track.tracker_records import TrackerConfig, with_overrides


def test_overrides_set_nested_fields_with_their_types():
    base = TrackerConfig()
    c = with_overrides(base, ["rival_frames=4", "fusion.num_cloud=150", "reflect_init=false",
                              "init_yaws=[1.5, -1.5]", "fusion.cap=1", "lookup_ratio=null", "mode=local",
                              "process_width=null", "rival_margin = 0.002"])
    assert (c.rival_frames, c.fusion.num_cloud, c.reflect_init) == (4, 150, False)
    assert c.init_yaws == (1.5, -1.5) and c.lookup_ratio is None and c.mode == "local"
    assert c.process_width is None and c.rival_margin == 0.002
    assert isinstance(c.fusion.cap, float) and c.fusion.cap == 1.0
    assert c.fusion.switch_margin == base.fusion.switch_margin and base.rival_frames == 10  # a copy
    assert with_overrides(base, []) == base


@pytest.mark.parametrize("text, words", [("nope=1", ["no field 'nope'", "rival_frames"]),
                                         ("fusion.zz=1", ["FusionConfig", "num_cloud"]),
                                         ("k.x=1", ["not a nested config"]), ("k", ["FIELD=VALUE"]),
                                         ("reflect_init=False", ["not a JSON value", "bool"]),
                                         ("k=8.5", ["does not fit", "int"]), ("k=true", ["does not fit"]),
                                         ("init_yaws=1.0", ["does not fit", "tuple"]),
                                         ("fusion=3", ["nested config", "fusion.FIELD=VALUE"]),
                                         ("fusion.cap=null", ["does not fit", "float"])])
def test_bad_overrides_name_the_problem(text, words):
    with pytest.raises(TorchtrackError) as e:
        with_overrides(TrackerConfig(), [text])
    assert all(w in str(e.value) for w in words) and text in str(e.value)


def test_best_of_stream_orders_a_streams_hypotheses():
    scores = torch.tensor([0.5, 0.1, 0.3, 0.2, 0.05, 0.4])
    stream = torch.tensor([0, 0, 0, 1, 1, 0])
    assert best_of_stream(scores, stream, 0, 3) == [1, 2, 5]
    assert best_of_stream(scores, stream, 1, 5) == [4, 3]
    allowed = torch.tensor([True, False, True, True, True, True])
    assert best_of_stream(scores, stream, 0, 2, allowed) == [2, 5]
    assert best_of_stream(scores, stream, 2, 2) == []
