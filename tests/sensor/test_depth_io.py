import json

import cv2
import numpy as np
import pytest
import torch

from torchtrack.errors import DataFileError, TorchtrackError
from torchtrack.sensor.camera import camera_preset, look_at
from torchtrack.sensor.depth_io import (ArraySequence, GroundTruth, RawSequence, Sequence, SequenceWriter,
                                        load_depth_array, open_sequence, read_depth_png, read_raw_depth,
                                        write_sequence)

CAM = camera_preset("kinect_v1_320", look_at((0.0, -2.6, 1.0), (0.0, 0.0, 1.0)))


def random_depth(T=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = 0.5 + 4.0 * torch.rand(T, 240, 320, generator=g)
    d[torch.rand(T, 240, 320, generator=g) < 0.2] = 0.0
    return d


def test_roundtrip_exact_to_a_millimetre(tmp_path):
    depth = random_depth()
    ts = np.array([0.0, 0.0333, 0.0667])
    gt = GroundTruth(pose=np.random.default_rng(0).normal(size=(3, 31)),
                     joints=np.random.default_rng(1).normal(size=(3, 51, 3)), shape=np.arange(13.0))
    path = write_sequence(tmp_path / "seq", depth, CAM, timestamps=ts, ground_truth=gt)
    seq = Sequence(path)
    assert len(seq) == 3 and seq.camera == CAM
    for i, frame in enumerate(seq):
        assert frame.index == i and frame.timestamp == pytest.approx(ts[i], abs=1e-9)
        assert frame.depth.dtype == torch.float32
        assert (frame.depth - depth[i]).abs().max() <= 0.5e-3 + 1e-6
        assert torch.equal(frame.depth == 0, depth[i] == 0)
    assert torch.equal(seq[-1].depth, seq.stack()[2])
    back = seq.ground_truth
    assert np.allclose(back.pose, gt.pose, atol=1e-6) and np.allclose(back.joints, gt.joints, atol=1e-6)
    assert back.rest_vertices is None and np.array_equal(back.shape, gt.shape)
    # Nothing but the sequence is left in the parent folder.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]


def test_writer_is_atomic(tmp_path):
    target = tmp_path / "take"
    with pytest.raises(RuntimeError):
        with SequenceWriter(target, CAM) as w:
            w.append(random_depth(1)[0])
            assert not target.exists()                      # invisible until closed
            raise RuntimeError("crash while recording")
    assert list(tmp_path.iterdir()) == []
    write_sequence(target, random_depth(2), CAM, fps=15.0)
    with pytest.raises(TorchtrackError, match="exists"):
        write_sequence(target, random_depth(1), CAM)
    write_sequence(target, random_depth(1, seed=3), CAM, overwrite=True)
    seq = Sequence(target)
    assert len(seq) == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["take"]
    assert Sequence(write_sequence(tmp_path / "t2", random_depth(3), CAM, fps=15.0)).timestamps[2] == \
        pytest.approx(2 / 15)


def make_sequence(tmp_path, T=2):
    return write_sequence(tmp_path / "seq", random_depth(T), CAM)


def test_truncated_png(tmp_path):
    path = make_sequence(tmp_path)
    png = path / "depth" / "000001.png"
    data = png.read_bytes()
    png.write_bytes(data[: len(data) // 2])
    seq = Sequence(path)
    with pytest.raises(DataFileError, match="000001.png.*truncated"):
        seq[1]
    png.write_bytes(data[:20] + b"\0" * (len(data) - 20))    # garbage body, right size
    with pytest.raises(DataFileError, match="000001.png"):
        seq[1]
    png.write_bytes(b"not a png at all")
    with pytest.raises(DataFileError, match="000001.png.*not a PNG"):
        seq[1]


def test_wrong_bit_depth_and_channels(tmp_path):
    path = make_sequence(tmp_path)
    png = path / "depth" / "000000.png"
    cv2.imwrite(str(png), np.zeros((240, 320), np.uint8))
    with pytest.raises(DataFileError, match="000000.png.*8-bit"):
        Sequence(path)[0]
    cv2.imwrite(str(png), np.zeros((240, 320, 3), np.uint16))
    with pytest.raises(DataFileError, match="000000.png.*3 channels"):
        Sequence(path)[0]


def test_mismatched_frame_size(tmp_path):
    path = make_sequence(tmp_path)
    cv2.imwrite(str(path / "depth" / "000001.png"), np.zeros((480, 640), np.uint16))
    seq = Sequence(path)
    seq[0]
    with pytest.raises(DataFileError, match="000001.png.*640x480.*320x240"):
        seq[1]


def test_missing_or_bad_manifest(tmp_path):
    path = make_sequence(tmp_path)
    (path / "camera.json").unlink()
    with pytest.raises(DataFileError, match="camera.json.*intrinsics"):
        Sequence(path)
    with pytest.raises(DataFileError, match="camera.json"):
        open_sequence(path)
    path2 = write_sequence(tmp_path / "b", random_depth(2), CAM)
    manifest = json.loads((path2 / "camera.json").read_text())
    del manifest["fx"]
    (path2 / "camera.json").write_text(json.dumps(manifest))
    with pytest.raises(DataFileError, match="camera.json.*lacks fx"):
        Sequence(path2)
    path3 = write_sequence(tmp_path / "c", random_depth(2), CAM)
    (path3 / "depth" / "000001.png").unlink()
    with pytest.raises(DataFileError, match="declares 2 frames but 1"):
        Sequence(path3)
    path4 = write_sequence(tmp_path / "d", random_depth(2), CAM, timestamps=[0.0, 0.1])
    (path4 / "timestamps.txt").write_text("0.0\n")
    with pytest.raises(DataFileError, match="timestamps.txt.*1 timestamps for 2 frames"):
        Sequence(path4)


def test_bad_ground_truth(tmp_path):
    with pytest.raises(DataFileError, match="ground_truth.npz.*pose"):
        write_sequence(tmp_path / "s", random_depth(2), CAM, ground_truth=GroundTruth(pose=np.zeros((3, 31))))
    assert list(tmp_path.iterdir()) == []
    path = write_sequence(tmp_path / "s", random_depth(2), CAM, ground_truth=GroundTruth(pose=np.zeros((2, 31))))
    gt = path / "ground_truth.npz"
    gt.write_bytes(gt.read_bytes()[:100])
    with pytest.raises(DataFileError, match="ground_truth.npz"):
        _ = Sequence(path).ground_truth


def test_npy_npz_stacks(tmp_path):
    mm = (random_depth(2) * 1000).round().numpy().astype(np.uint16)
    np.save(tmp_path / "mm.npy", mm)
    got = load_depth_array(tmp_path / "mm.npy")
    assert got.shape == (2, 240, 320) and torch.allclose(got, torch.from_numpy(mm.astype(np.float32)) / 1000)
    metres = random_depth(2).numpy()
    np.savez(tmp_path / "m.npz", depth=metres, other=np.zeros(3))
    assert torch.equal(load_depth_array(tmp_path / "m.npz"), torch.from_numpy(metres))
    seq = open_sequence(tmp_path / "m.npz", camera=CAM)
    assert isinstance(seq, ArraySequence) and len(seq) == 2 and torch.equal(seq[1].depth, torch.from_numpy(metres[1]))
    bad = metres.copy()
    bad[0, 3, 4] = np.nan
    bad[1, 0, 0] = np.inf
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(DataFileError, match="nan.npy.*2 NaN/inf"):
        load_depth_array(tmp_path / "nan.npy")
    np.save(tmp_path / "neg.npy", -metres)
    with pytest.raises(DataFileError, match="neg.npy.*negative"):
        load_depth_array(tmp_path / "neg.npy")
    np.save(tmp_path / "4d.npy", metres[None])
    with pytest.raises(DataFileError, match="4d.npy.*shape"):
        load_depth_array(tmp_path / "4d.npy")
    (tmp_path / "junk.npy").write_bytes(b"junk")
    with pytest.raises(DataFileError, match="junk.npy"):
        load_depth_array(tmp_path / "junk.npy")
    with pytest.raises(DataFileError, match="m.npz.*expected"):
        ArraySequence(load_depth_array(tmp_path / "m.npz"), camera_preset("kinect_v1"), source=tmp_path / "m.npz")
    with pytest.raises(DataFileError, match="camera.json"):
        open_sequence(tmp_path / "m.npz")                       # no intrinsics anywhere


def test_raw_frames(tmp_path):
    mm = (random_depth(3) * 1000).round().numpy().astype("<u2")
    for i in range(3):
        mm[i].tofile(tmp_path / f"frame-{i:03d}")
    (tmp_path / "COPYING").write_text("licence text")
    seq = RawSequence.from_folder(tmp_path, CAM, pattern="frame-*")
    assert len(seq) == 3
    assert torch.allclose(seq[2].depth, torch.from_numpy(mm[2].astype(np.float32)) / 1000)
    with pytest.raises(DataFileError, match="COPYING.*12 bytes, expected 320x240x2 = 153600"):
        read_raw_depth(tmp_path / "COPYING", 320, 240)
    # "*" skips documentation that travels with frames (COPYING, README.md, camera.json) ...
    (tmp_path / "README.md").write_text("about these frames")
    (tmp_path / "camera.json").write_text("{}")
    everything = RawSequence.from_folder(tmp_path, CAM)
    assert [f.name for f in everything.files] == ["frame-000", "frame-001", "frame-002"]
    # ... but not a short frame, which is an error naming it
    (tmp_path / "frame-003").write_bytes(b"\0" * 100)
    bad = RawSequence.from_folder(tmp_path, CAM)
    with pytest.raises(DataFileError, match="frame-003.*100 bytes"):
        bad[3]
    with pytest.raises(DataFileError, match="no files match"):
        RawSequence.from_folder(tmp_path, CAM, pattern="*.png")


def test_png_reader_scale(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.full((4, 5), 1234, np.uint16))
    assert np.allclose(read_depth_png(tmp_path / "a.png"), 1.234)
    assert np.allclose(read_depth_png(tmp_path / "a.png", depth_scale=0.0001), 0.1234)
    with pytest.raises(DataFileError, match="missing.png"):
        read_depth_png(tmp_path / "missing.png")
