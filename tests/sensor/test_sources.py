"""Recording sources: RealSense recordings written with rs.software_device + rs.recorder and
Azure Kinect-layout .mkv files written from rendered depth, read back bit for bit; the dispatch
from a path or live spec; missing extras, corrupt recordings; `torchtrack convert`."""

import json
import sys

import numpy as np
import pytest
import torch

from torchtrack.errors import DataFileError
from torchtrack.sensor.camera import PinholeCamera, look_at
from torchtrack.sensor.depth_io import FrameError, Sequence, open_sequence

FRAMES = 4


def _rendered_units(camera, frames=FRAMES):
    """Depth units (T, H, W) uint16 millimetres: the mannequin in the room, the camera panning."""
    from torchtrack.sensor.mannequin import mannequin_mesh
    from torchtrack.sensor.scene import default_room, render_scene

    v, f = mannequin_mesh(face_count=1500)
    out = []
    for t in range(frames):
        cam = camera.with_extrinsics(look_at((0.1 * t, -2.6, 1.0), (0.0, 0.0, 1.0)))
        d = render_scene(v, f, cam, default_room()).depth.reshape(cam.shape)
        out.append(np.round(d.numpy() * 1000.0).astype(np.uint16))
    return np.stack(out)


@pytest.fixture(scope="module")
def k4a_camera():
    return PinholeCamera(fx=252.123456, fy=252.654321, cx=161.25, cy=143.75, width=320, height=288)


@pytest.fixture(scope="module")
def mkv(tmp_path_factory, k4a_camera):
    pytest.importorskip("av", reason="the k4a extra (PyAV) is not installed")
    from torchtrack.sensor.sources.mkv_writer import k4a_calibration_json, write_k4a_mkv

    units = _rendered_units(k4a_camera)
    stamps_us = 2_000_000 + np.array([0, 33_333, 66_667, 100_000])
    cal = k4a_calibration_json(k4a_camera.fx, k4a_camera.fy, k4a_camera.cx, k4a_camera.cy, "NFOV_2X2BINNED")
    path = write_k4a_mkv(tmp_path_factory.mktemp("mkv") / "take.mkv", units, stamps_us, cal, "NFOV_2X2BINNED",
                         start_offset_us=1_500_000)
    return path, units, stamps_us


def test_mkv_round_trip_bit_identical(mkv, k4a_camera):
    path, units, stamps_us = mkv
    seq = open_sequence(path)
    assert len(seq) == FRAMES and (units > 0).mean() > 0.5
    for i in range(FRAMES):
        assert np.array_equal(seq.raw(i), units[i])
        assert torch.equal(seq[i].depth, torch.from_numpy(units[i].astype(np.float32) * np.float32(0.001)))
    np.testing.assert_array_equal(np.round(seq.timestamps * 1e6).astype(np.int64), stamps_us)
    for got, want in zip(seq.camera.intrinsics_tuple(), k4a_camera.intrinsics_tuple()):
        assert abs(got - want) <= 1e-6
    assert seq.metadata["depth_mode"] == "NFOV_2X2BINNED" and not seq.camera.has_extrinsics


def test_mkv_layout_read_by_ffmpeg_decoder(mkv):
    """FFmpeg's own rawvideo decoder (b16g -> gray16be) gives the same frames as the raw blocks."""
    import av

    path, units, _ = mkv
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.codec_context.pix_fmt == "gray16be" and s.metadata.get("title") == "DEPTH"
        frames = [f.to_ndarray() for f in c.decode(s)]
    assert len(frames) == FRAMES and all(np.array_equal(a, b) for a, b in zip(frames, units))


def test_mkv_corrupt_and_truncated(tmp_path, mkv):
    pytest.importorskip("av")
    path, units, _ = mkv
    junk = tmp_path / "junk.mkv"
    junk.write_bytes(b"this is not matroska" * 100)
    with pytest.raises(DataFileError, match="junk.mkv"):
        open_sequence(junk)
    data = path.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) - units[0].nbytes // 2])  # the last frame's block is cut in half
    seq = open_sequence(cut)
    assert np.array_equal(seq.raw(0), units[0])
    if len(seq) == FRAMES:  # the demuxer delivered the short block: that frame is lost, not the run
        with pytest.raises(FrameError, match="cut.mkv") as e:
            seq.depth(FRAMES - 1)
        assert e.value.reason == "truncated"
    else:
        assert len(seq) == FRAMES - 1
    empty = tmp_path / "empty.mkv"
    empty.write_bytes(b"")
    with pytest.raises(DataFileError, match="empty.mkv.*empty"):
        open_sequence(empty)


@pytest.fixture(scope="module")
def rs_recording(tmp_path_factory):
    pytest.importorskip("pyrealsense2", reason="the realsense extra (pyrealsense2) is not installed or cannot load (libusb-1.0)",
                        exc_type=ImportError)
    from torchtrack.sensor.sources.realsense import write_realsense_recording

    camera = PinholeCamera(fx=290.123456, fy=290.654321, cx=159.37, cy=119.81, width=320, height=240)
    units = _rendered_units(camera)
    stamps = 12.5 + np.arange(FRAMES) / 30.0
    path = write_realsense_recording(tmp_path_factory.mktemp("rs") / "take.db3", units, camera, stamps)
    return path, units, stamps, camera


def test_realsense_round_trip_bit_identical(rs_recording):
    path, units, stamps, camera = rs_recording
    seq = open_sequence(path)
    assert len(seq) == FRAMES and seq.depth_scale == 0.001
    for i in range(FRAMES):
        assert np.array_equal(seq.raw(i), units[i])
        assert torch.equal(seq[i].depth, torch.from_numpy(units[i].astype(np.float32) * np.float32(0.001)))
    np.testing.assert_allclose(seq.timestamps, stamps, rtol=0, atol=1e-9)
    # librealsense stores intrinsics as float32: exact to that, and within 1e-6 of the float64 given
    for got, want in zip(seq.camera.intrinsics_tuple(), camera.intrinsics_tuple()):
        assert got == float(np.float32(want)) and abs(got - want) <= 1e-6 * max(1.0, abs(want))


def test_realsense_corrupt_recordings(tmp_path, rs_recording):
    path = rs_recording[0]
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"\x00garbage" * 64)
    with pytest.raises(DataFileError, match="junk.db3.*SQLite"):
        open_sequence(junk)
    cut = tmp_path / "cut.db3"
    cut.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(DataFileError, match="cut.db3"):
        open_sequence(cut)
    with pytest.raises(DataFileError, match="missing.bag.*not found"):
        open_sequence(tmp_path / "missing.bag")


@pytest.mark.parametrize("module, extra, also", [("pyrealsense2", "realsense", "libusb-1.0"),
                                                 ("av", "k4a", "PyAV"), ("rerun", "viewer", "3.11")])
def test_missing_extra_message_names_the_extra(monkeypatch, module, extra, also):
    from torchtrack.sensor.sources import MissingExtraError, require

    monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
    with pytest.raises(MissingExtraError) as e:
        require(module, "doing X")
    assert f"torchtrack[{extra}]" in str(e.value) and also in str(e.value) and "doing X" in str(e.value)


def test_missing_extra_through_open_sequence(monkeypatch, tmp_path):
    from torchtrack.sensor.sources import MissingExtraError

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    (tmp_path / "a.db3").write_bytes(b"x")
    with pytest.raises(MissingExtraError, match=r"torchtrack\[realsense\].*libusb"):
        open_sequence(tmp_path / "a.db3")


def test_live_sequence_captures_in_order():
    from torchtrack.sensor.sources.live import Grabber, LiveSequence, parse_live_spec

    cam = PinholeCamera(fx=100, fy=100, cx=7.5, cy=5.5, width=16, height=12)
    log, closed = [], []

    def grab():
        log.append(len(log))
        return np.full((12, 16), 1000 + len(log), np.uint16), 0.5 + len(log) / 30

    seq = LiveSequence(Grabber(grab, lambda: closed.append(1), cam, 0.001), max_frames=3)
    assert len(seq) == 3 and np.isnan(seq.timestamps).all() and not log
    f = seq[1]  # frame 1 needs frame 0 captured first
    assert len(log) == 2 and f.timestamp == pytest.approx(0.5 + 2 / 30)
    assert float(f.depth[0, 0]) == pytest.approx(1.002)
    assert float(seq[0].depth[0, 0]) == pytest.approx(1.001) and len(log) == 2  # kept, not re-captured
    seq[2]
    assert closed == [1] and np.isfinite(seq.timestamps).all()
    assert parse_live_spec("k4a:0") == ("k4a", "0") and parse_live_spec("realsense:") == ("realsense", "")


def test_convert_cli_recording_to_sequence(mkv, tmp_path):
    from torchtrack.cli import main

    path, units, stamps_us = mkv
    out = tmp_path / "seq"
    assert main(["convert", str(path), str(out), "--no-progress"]) == 0
    seq, src = Sequence(out), open_sequence(path)
    assert len(seq) == FRAMES and seq.camera.intrinsics_tuple() == src.camera.intrinsics_tuple()
    np.testing.assert_allclose(seq.timestamps, stamps_us / 1e6, atol=1e-9)
    assert all(torch.equal(seq[i].depth, src[i].depth) for i in range(FRAMES))
    assert main(["convert", str(path), str(out), "--no-progress"]) == 2  # exists, no --overwrite
    assert main(["convert", str(tmp_path / "nope.mkv"), str(tmp_path / "o2")]) == 1


@pytest.mark.realdata
@pytest.mark.slow  # opt-in: pytest -m realdata
def test_real_azure_kinect_recording(shared_data):
    """The pyk4a test recording: one capture, depth at device time 800222 us (pyk4a's own
    test expects depth_timestamp_usec == 800222), NFOV unbinned, intrinsics from the
    calibration attachment equal those computed from calibration.json."""
    pytest.importorskip("av")
    folder = shared_data / "azure-kinect"
    seq = open_sequence(folder / "recording.mkv")
    assert len(seq) == 1 and seq.camera.shape == (576, 640)
    assert round(seq.timestamps[0] * 1e6) == 800222
    cal = json.loads((folder / "calibration.json").read_text())
    depth = next(c for c in cal["CalibrationInformation"]["Cameras"] if c["Location"] == "CALIBRATION_CameraLocationD0")
    cx, cy, fx, fy = depth["Intrinsics"]["ModelParameters"][:4]
    want = (fx * 1024, fy * 1024, cx * 1024 - 192 - 0.5, cy * 1024 - 180 - 0.5, 640, 576)  # SDK NFOV_UNBINNED
    assert all(abs(g - w) <= 1e-6 for g, w in zip(seq.camera.intrinsics_tuple(), want))
    d = seq[0].depth
    assert 0.5 < (d > 0).float().mean() < 1.0 and 0.2 < float(d[d > 0].median()) < 4.0


def test_frame_store_drops_frames_with_repeated_timestamps():
    from torchtrack.sensor.sources._common import FrameStore, increasing

    store = FrameStore((3, 4))
    for i in range(6):
        store.append(np.full((3, 4), i, np.uint16))
    keep = increasing(np.array([0.0, 1.0, 1.0, 0.5, 2.0, 3.0]))
    assert keep.tolist() == [True, True, False, False, True, True]
    store.keep(keep)
    store.append(np.full((3, 4), 9, np.uint16))
    assert [int(store[i][0, 0]) for i in range(len(store))] == [0, 1, 4, 5, 9]


def _shrink_block(data: bytes, k: int, n: int) -> bytes:
    """The file with frame k's depth block n bytes short (its SimpleBlock, Cluster and Segment
    sizes adjusted: the writer uses 8-byte sizes), i.e. a well-formed file with a bad frame."""
    def size_at(b, i):
        return int.from_bytes(b[i + 1:i + 8], "big")

    def set_size(b, i, v):
        b[i + 1:i + 8] = v.to_bytes(7, "big")

    b = bytearray(data)
    seg = data.index(bytes.fromhex("18538067")) + 4
    clusters = [i for i in range(len(data)) if data.startswith(bytes.fromhex("1f43b675"), i)]
    c = clusters[k] + 4
    tc = c + 8  # the Timecode element: E7, an 8-byte size, its value; then the SimpleBlock (A3)
    blk = tc + 1 + 8 + size_at(data, tc + 1)
    assert data[blk] == 0xA3
    blk += 1
    end = blk + 8 + size_at(data, blk)
    for at in (seg, c, blk):
        set_size(b, at, size_at(data, at) - n)
    del b[end - n:end]
    return bytes(b)


def test_mkv_wrong_size_block_is_one_lost_frame(mkv, tmp_path):
    path, units, _ = mkv
    bad = tmp_path / "bad_block.mkv"
    bad.write_bytes(_shrink_block(path.read_bytes(), 1, 640))
    seq = open_sequence(bad)
    assert len(seq) == FRAMES
    with pytest.raises(FrameError, match="bad_block.mkv.*frame 1.*bytes") as e:
        seq.depth(1)
    assert e.value.reason == "truncated" and e.value.frame == 1
    assert all(np.array_equal(seq.raw(i), units[i]) for i in (0, 2, 3))
