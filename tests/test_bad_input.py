"""Bad inputs, every reader and entry point: each problem is a TorchtrackError (a DataFileError
where a file is at fault) whose message names the file and says what is wrong, never a
traceback. Per-frame faults are FrameErrors with a reason code (a tracker loses that frame
only). Cases: truncated, empty, garbage, wrong dtype or bit depth, wrong size, NaN,
negative, absurd values, missing, extra or mistyped JSON fields, non-monotonic timestamps,
a file where a folder is expected and a folder where a file is expected."""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchtrack.errors import DataFileError, TorchtrackError
from torchtrack.io_utils import save_npz_checked
from torchtrack.sensor.camera import camera_preset, look_at
from torchtrack.sensor.depth_io import (FrameError, Sequence, check_depth_frame, open_sequence, read_camera_json,
                                        write_sequence)

CAM = camera_preset("kinect_v1_320", look_at((0.0, -2.6, 1.0), (0.0, 0.0, 1.0)))
H, W = CAM.shape


def _depth(T=3) -> torch.Tensor:
    d = torch.full((T, H, W), 3.0)
    d[:, 60:200, 140:180] = 2.5  # a box in front of the wall
    return d


def _raises(call, name: str, match: str, kind=TorchtrackError):
    with pytest.raises(kind) as exc:
        call()
    msg = str(exc.value)
    assert name in msg, f"message does not name {name!r}: {msg}"
    assert re.search(match, msg), f"{match!r} not in {msg!r}"
    return exc.value


# ------------------------------------------------------------------ sequence folders
def _manifest_case(edit):
    def build(tmp: Path):
        seq = write_sequence(tmp / "seq", _depth(), CAM)
        m = json.loads((seq / "camera.json").read_text())
        edit(m)
        (seq / "camera.json").write_text(json.dumps(m))
        return (lambda: open_sequence(seq)), "camera.json"
    return build


def _file_case(rel: str, content):
    """Replace ``rel`` inside a fresh sequence by ``content`` (bytes, str, or a callable(path))."""
    def build(tmp: Path):
        seq = write_sequence(tmp / "seq", _depth(), CAM)
        p = seq / rel
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
        if callable(content):
            content(p)
        elif isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        return (lambda: open_sequence(seq)), Path(rel).name
    return build


def _put(key, value):
    return lambda m: m.__setitem__(key, value)


SEQUENCE_CASES = {
    "manifest truncated": (_file_case("camera.json", '{"width": 320, "hei'), "not a readable JSON"),
    "manifest empty": (_file_case("camera.json", ""), "is empty"),
    "manifest is a folder": (_file_case("camera.json", lambda p: p.mkdir()), "is a folder"),
    "manifest not an object": (_file_case("camera.json", "[1, 2, 3]"), "JSON object"),
    "missing field": (_manifest_case(lambda m: m.pop("fx")), "lacks fx"),
    "mistyped field": (_manifest_case(_put("depth_sacle", 0.001)), "did you mean 'depth_scale'"),
    "NaN focal length": (_manifest_case(_put("fx", float("nan"))), "'fx' must be a finite number"),
    "text focal length": (_manifest_case(_put("fx", "580")), "'fx' must be a finite number"),
    "negative width": (_manifest_case(_put("width", -320)), "'width' = -320 is out of range"),
    "absurd width": (_manifest_case(_put("width", 10 ** 6)), "'width' = 1000000 is out of range"),
    "absurd focal length": (_manifest_case(_put("fx", 1e9)), "'fx' = .* is out of range"),
    "fractional height": (_manifest_case(_put("height", 240.5)), "whole number"),
    "not a rotation": (_manifest_case(_put("T_cam_from_world", (2 * np.eye(4)).tolist())), "not a rigid"),
    "extrinsics not 4x4": (_manifest_case(_put("T_cam_from_world", [[1, 0], [0, 1]])), r"\(4, 4\)"),
    "distortion model": (_manifest_case(_put("model", "kannala_brandt")), "only 'pinhole'"),
    "newer version": (_manifest_case(_put("version", 99)), "newer than this reader"),
    "version not a number": (_manifest_case(_put("version", "one")), "'version' must be a finite number"),
    "negative depth scale": (_manifest_case(_put("depth_scale", -0.001)), "'depth_scale' = -0.001 is out of range"),
    "frame count": (_manifest_case(_put("num_frames", 5)), "declares 5 frames but 3"),
    "negative fps": (_manifest_case(_put("fps", -30)), "'fps' = -30 is out of range"),
    "non-monotonic timestamps.txt": (_file_case("timestamps.txt", "0.0\n0.1\n0.05\n"), "must increase: frame 2"),
    "repeated timestamps": (_file_case("timestamps.txt", "0.0\n0.1\n0.1\n"), "must increase"),
    "timestamps not numbers": (_file_case("timestamps.txt", "a\nb\nc\n"), "one number"),
    "NaN timestamp": (_file_case("timestamps.txt", "0\nnan\n0.2\n"), "NaN"),
    "timestamps too few": (_file_case("timestamps.txt", "0\n0.1\n"), "2 timestamps for 3 frames"),
    "non-monotonic manifest timestamps": (_manifest_case(_put("timestamps", [0.2, 0.1, 0.3])), "must increase"),
    "manifest timestamps not a list": (_manifest_case(_put("timestamps", {"a": 1})), "list of numbers"),
    "depth folder missing": (_file_case("depth", lambda p: None), "missing depth/ folder"),
    "depth is a file": (_file_case("depth", b"not a folder"), "is a file, expected the depth/ folder"),
}


@pytest.mark.parametrize("case", list(SEQUENCE_CASES))
def test_sequence_folder(case, tmp_path):
    build, match = SEQUENCE_CASES[case]
    call, name = build(tmp_path)
    _raises(call, name, match, DataFileError)


def test_unknown_manifest_fields_are_named_in_a_warning(tmp_path, caplog):
    call, _ = _manifest_case(_put("serial_number", "A123"))(tmp_path)
    assert len(call()) == 3
    assert "camera.json" in caplog.text and "serial_number" in caplog.text


def test_sequence_paths(tmp_path):
    _raises(lambda: open_sequence(tmp_path / "nowhere"), "nowhere", "not found", DataFileError)
    (tmp_path / "file").write_text("x")
    _raises(lambda: open_sequence(tmp_path / "file"), "file", "not a sequence folder", DataFileError)
    _raises(lambda: Sequence(tmp_path / "file"), "file", "is a file, expected a sequence folder", DataFileError)
    (tmp_path / "empty").mkdir()
    _raises(lambda: open_sequence(tmp_path / "empty"), "camera.json", "missing camera.json", DataFileError)


# ------------------------------------------------------------------ frames (per-frame faults)
def _png_frame(write):
    def build(tmp: Path):
        seq = write_sequence(tmp / "seq", _depth(), CAM)
        png = seq / "depth" / "000001.png"
        png.unlink()
        write(png)
        s = open_sequence(seq)
        assert s[0].depth.shape == (H, W) and s[2].depth.shape == (H, W)  # the other frames are fine
        return (lambda: check_depth_frame(s[1].depth, s.files[1], 1)), "000001.png"
    return build


def _png(value, dtype=np.uint16, shape=(H, W)):
    return lambda p: cv2.imwrite(str(p), np.full(shape, value, dtype))


def _truncate(p: Path):
    write_sequence(p.parent.parent.parent / "tmp_seq", _depth(1), CAM)
    data = (p.parent.parent.parent / "tmp_seq" / "depth" / "000000.png").read_bytes()
    p.write_bytes(data[: len(data) // 2])


FRAME_CASES = {
    "truncated PNG": (_png_frame(_truncate), "truncated", "truncated"),
    "empty PNG": (_png_frame(lambda p: p.write_bytes(b"")), "truncated", r"empty \(0 bytes\)"),
    "not a PNG": (_png_frame(lambda p: p.write_bytes(b"GIF89a" + b"\0" * 100)), "corrupt", "not a PNG"),
    "corrupt PNG body": (_png_frame(lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x13" * 200 + b"IEND\xaeB`\x82")),
                         "corrupt", "could not be decoded"),
    "8-bit PNG": (_png_frame(_png(200, np.uint8)), "bit_depth", "8-bit"),
    "RGB PNG": (_png_frame(_png(2000, shape=(H, W, 3))), "bit_depth", "3 channels"),
    "wrong size": (_png_frame(_png(2000, shape=(480, 640))), "wrong_size", "640x480.*320x240"),
    "folder instead of PNG": (_png_frame(lambda p: p.mkdir()), "unreadable", "is a folder"),
    "all zero": (_png_frame(_png(0)), "empty", "no depth at all"),
    "65535 everywhere": (_png_frame(_png(65535)), "out_of_range", "no depth within 20 m"),
}


@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_sequence_frame(case, tmp_path):
    build, reason, match = FRAME_CASES[case]
    call, name = build(tmp_path)
    err = _raises(call, name, match, FrameError)
    assert err.reason == reason and err.frame == 1


def test_check_depth_frame_values():
    d = torch.full((H, W), 2.0)
    check_depth_frame(d, "x")
    for value, reason in ((float("nan"), "non_finite"), (float("inf"), "non_finite"), (-1.0, "negative")):
        bad = d.clone()
        bad[3, 4] = value
        with pytest.raises(FrameError, match="frame 7") as exc:
            check_depth_frame(bad, "some.png", 7)
        assert exc.value.reason == reason and "some.png" in str(exc.value)


# ------------------------------------------------------------------ raw frames
def _raw_folder(tmp: Path, bad: bytes | None = None) -> Path:
    folder = tmp / "raw"
    folder.mkdir()
    for i in range(3):
        (_depth(1)[0].numpy() * 1000).astype("<u2").tofile(folder / f"f{i}.raw")
    if bad is not None:
        (folder / "f1.raw").write_bytes(bad)
    return folder


RAW_CASES = {
    "truncated raw": (b"\1" * 1000, "truncated", "1000 bytes, expected 320x240x2 = 153600"),
    "empty raw": (b"", "truncated", "0 bytes"),
    "8-bit raw": (b"\1" * (W * H), "truncated", "76800 bytes.*check width, height and dtype"),
    "too large raw": (b"\1" * (W * H * 4), "wrong_size", "307200 bytes"),
    "65535 everywhere": (np.full(W * H, 65535, "<u2").tobytes(), "out_of_range", "no depth within"),
    "all zero": (np.zeros(W * H, "<u2").tobytes(), "empty", "no depth at all"),
}


@pytest.mark.parametrize("case", list(RAW_CASES))
def test_raw_frame(case, tmp_path):
    content, reason, match = RAW_CASES[case]
    seq = open_sequence(_raw_folder(tmp_path, content), CAM)
    assert seq[0].depth.shape == (H, W)
    err = _raises(lambda: check_depth_frame(seq[1].depth, seq.files[1], 1), "f1.raw", match, FrameError)
    assert err.reason == reason and err.frame == 1


def test_raw_paths(tmp_path):
    folder = _raw_folder(tmp_path)
    _raises(lambda: open_sequence(folder), "camera.json", "missing camera.json", DataFileError)
    _raises(lambda: open_sequence(folder / "f0.raw", CAM), "f0.raw", "not a sequence folder", DataFileError)


# ------------------------------------------------------------------ npy / npz stacks
def _stack(tmp: Path, name: str, write) -> Path:
    p = tmp / name
    write(p)
    return p


def _mm(value=2500, T=3):
    return np.full((T, H, W), value, np.uint16)


def _frame1(a: np.ndarray, value) -> np.ndarray:
    a = a.astype(np.float32) / 1000
    a[1, 10:20, 10:20] = value
    return a


def _cut(p: Path, a):
    np.save(p, a)
    p.write_bytes(p.read_bytes()[:5000])


STACK_OPEN_CASES = {
    "truncated npy": ("s.npy", lambda p: _cut(p, _mm()), r"truncated: the header declares \(3, 240, 320\)"),
    "empty npy": ("s.npy", lambda p: p.write_bytes(b""), r"empty \(0 bytes\)"),
    "garbage npy": ("s.npy", lambda p: p.write_bytes(b"garbage" * 30), "bad header"),
    "pickled objects": ("s.npy", lambda p: np.save(p, np.array([{"a": 1}], dtype=object)), "pickled"),
    "complex dtype": ("s.npy", lambda p: np.save(p, _mm().astype(np.complex64)), "dtype complex64"),
    "bool dtype": ("s.npy", lambda p: np.save(p, _mm() > 0), "dtype bool"),
    "4-D stack": ("s.npy", lambda p: np.save(p, _mm()[None]), r"shape \(1, 3, 240, 320\)"),
    "wrong frame size": ("s.npy", lambda p: np.save(p, np.zeros((3, 480, 640), np.uint16)),
                         r"expected \(T, 240, 320\)"),
    "npz without depth": ("s.npz", lambda p: np.savez(p, a=_mm(), b=_mm()), "say which is the depth stack"),
    "truncated npz": ("s.npz", lambda p: (np.savez(p, depth=_mm()), p.write_bytes(p.read_bytes()[:400])),
                      "not a readable npy/npz"),
    "folder named .npy": ("s.npy", lambda p: p.mkdir(), "is a folder"),
}


@pytest.mark.parametrize("case", list(STACK_OPEN_CASES))
def test_stack_file(case, tmp_path):
    name, write, match = STACK_OPEN_CASES[case]
    p = _stack(tmp_path, name, write)
    _raises(lambda: open_sequence(p, CAM), name, match, DataFileError)


STACK_FRAME_CASES = {
    "NaN in one frame": (lambda p: np.save(p, _frame1(_mm(), np.nan)), "non_finite", "frame 1: .*100 NaN/inf"),
    "inf in one frame": (lambda p: np.save(p, _frame1(_mm(), np.inf)), "non_finite", "NaN/inf"),
    "negative in one frame": (lambda p: np.save(p, _frame1(_mm(), -1.0)), "negative", "100 negative"),
    "65535 everywhere": (lambda p: np.save(p, _mm(65535)), "out_of_range", "within 20 m.*65.5 m"),
    "millimetres as floats": (lambda p: np.save(p, _mm().astype(np.float32)), "out_of_range", "depth_scale"),
    "all zero": (lambda p: np.save(p, _mm(0)), "empty", "no depth at all"),
}


@pytest.mark.parametrize("case", list(STACK_FRAME_CASES))
def test_stack_frame(case, tmp_path):
    write, reason, match = STACK_FRAME_CASES[case]
    p = _stack(tmp_path, "s.npy", write)
    seq = open_sequence(p, CAM)
    if reason in ("non_finite", "negative"):
        check_depth_frame(seq[0].depth, p, 0)  # only frame 1 is bad
    err = _raises(lambda: check_depth_frame(seq[1].depth, p, 1), "s.npy", match, FrameError)
    assert err.reason == reason and err.frame == 1


# ------------------------------------------------------------------ single 16-bit PNG frames
@pytest.mark.parametrize("case,write,match", [
    ("8-bit", _png(100, np.uint8), "8-bit"),
    ("wrong size", _png(1000, shape=(100, 100)), "100x100"),
    ("empty", lambda p: p.write_bytes(b""), "empty"),
    ("truncated", lambda p: (cv2.imwrite(str(p), np.full((H, W), 7, np.uint16)),
                             p.write_bytes(p.read_bytes()[:60])), "truncated"),
])
def test_single_png_frame(case, write, match, tmp_path):
    p = tmp_path / "frame.png"
    write(p)
    _raises(lambda: open_sequence(p, CAM), "frame.png", match, FrameError)


# ------------------------------------------------------------------ camera.json
def _camera_file(content):
    def build(tmp: Path) -> Path:
        p = tmp / "camera.json"
        if callable(content):
            content(p)
        else:
            p.write_text(content if isinstance(content, str) else json.dumps(content))
        return p
    return build


def _cam(**kw):
    d = CAM.to_dict()
    d.update(kw)
    return {k: v for k, v in d.items() if v is not None}


CAMERA_CASES = {
    "missing": (lambda p: None, "not found"),
    "folder": (lambda p: p.mkdir(), "is a folder"),
    "empty": ("", "is empty"),
    "truncated": ('{"fx": 5', "not a readable JSON"),
    "a list": ([1, 2], "JSON object"),
    "missing fields": ({"width": 320, "height": 240}, "lacks fx, fy, cx, cy"),
    "mistyped field": (_cam(fxx=580.0), "did you mean 'fx'"),
    "NaN": (_cam(cy=float("nan")), "'cy' must be a finite number"),
    "negative focal": (_cam(fx=-580.0), "'fx' = -580.0 is out of range"),
    "principal point outside": (_cam(cx=5000.0), "'cx' = 5000.0 is out of range"),
    "absurd size": (_cam(width=65535, height=65535), "out of range"),
    "translation in millimetres": (_cam(T_cam_from_world=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2600000],
                                                          [0, 0, 0, 1]]), "within 1 km"),
    "wrapped camera lacks fields": ({"camera": {"fx": 1.0}}, "lacks width"),
}


@pytest.mark.parametrize("case", list(CAMERA_CASES))
def test_camera_json(case, tmp_path):
    content, match = CAMERA_CASES[case]
    p = _camera_file(content)(tmp_path)
    _raises(lambda: read_camera_json(p), "camera.json", match, DataFileError)


def test_sidecar_camera_json_is_checked(tmp_path):
    np.save(tmp_path / "s.npy", _mm())
    (tmp_path / "camera.json").write_text(json.dumps(_cam(fy=float("inf"))))
    _raises(lambda: open_sequence(tmp_path / "s.npy"), "camera.json", "'fy' must be a finite number", DataFileError)


# ------------------------------------------------------------------ actor files
@pytest.fixture(scope="module")
def actor_arrays(body_model, tmp_path_factory):
    from torchtrack.body import Actor

    p = Actor.benchmark(body_model, "M1").save(tmp_path_factory.mktemp("actor") / "ok.actor.npz")
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "checksum_sha256"}


def _edited(arrays: dict, **kw) -> dict:
    out = dict(arrays)
    for k, v in kw.items():
        if v is None:
            out.pop(k)
        else:
            out[k] = v(out[k]) if callable(v) else v
    return out


def _nan_first(v):
    v = v.copy()
    v[0, 0] = np.nan
    return v


ACTOR_CASES = {
    "truncated": (lambda a, p: (save_npz_checked(p, a), p.write_bytes(p.read_bytes()[:3000])), "truncated"),
    "empty": (lambda a, p: p.write_bytes(b""), r"empty \(0 bytes\)"),
    "garbage": (lambda a, p: p.write_bytes(b"garbage" * 10), "not an npz archive"),
    "garbage zip": (lambda a, p: p.write_bytes(b"PK\x03\x04 garbage" * 10), "truncated or not an npz"),
    "folder": (lambda a, p: p.mkdir(), "is a folder"),
    "an .npy array": (lambda a, p: p.write_bytes(_npy_bytes(a["rest_vertices"])), "single .npy array"),
    "pickled objects": (lambda a, p: np.savez(p, obj=np.array([{"x": 1}], dtype=object)), "pickled"),
    "no checksum": (lambda a, p: np.savez(p, **a), "no checksum"),
    "checksum mismatch": (lambda a, p: _tampered(a, p), "checksum mismatch"),
    "missing rest_vertices": (lambda a, p: save_npz_checked(p, _edited(a, rest_vertices=None)),
                              "lacks array 'rest_vertices'"),
    "missing name": (lambda a, p: save_npz_checked(p, _edited(a, name=None)), "lacks array 'name'"),
    "NaN vertex": (lambda a, p: save_npz_checked(p, _edited(a, rest_vertices=_nan_first)), "1 NaN/inf"),
    "millimetres": (lambda a, p: save_npz_checked(p, _edited(a, rest_vertices=lambda v: v * 1000)), "m tall"),
    "integer vertices": (lambda a, p: save_npz_checked(p, _edited(a, rest_vertices=lambda v: v.astype(np.int32))),
                         "expected float"),
    "wrong vertex count": (lambda a, p: save_npz_checked(p, _edited(a, rest_vertices=lambda v: v[:-1])),
                           "vertices, the body model"),
    "newer version": (lambda a, p: save_npz_checked(p, _edited(a, format_version=np.array(99))), "version 99"),
    "numeric name": (lambda a, p: save_npz_checked(p, _edited(a, name=np.array(3.0))), "must be text"),
}


def _npy_bytes(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _tampered(a: dict, p: Path) -> None:
    save_npz_checked(p, a)
    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["rest_vertices"] = arrays["rest_vertices"] + 0.01
    np.savez(p, **arrays)


@pytest.mark.parametrize("case", list(ACTOR_CASES))
def test_actor_file(case, body_model, actor_arrays, tmp_path):
    from torchtrack.body import Actor

    write, match = ACTOR_CASES[case]
    p = tmp_path / "bad.actor.npz"
    write(actor_arrays, p)
    _raises(lambda: Actor.load(p, body_model), "bad.actor.npz", match, DataFileError)
    _raises(lambda: Actor.from_spec(body_model, str(p)), "bad.actor.npz", match, DataFileError)


def test_actor_spec_not_found(body_model, tmp_path):
    from torchtrack.body import Actor

    _raises(lambda: Actor.from_spec(body_model, str(tmp_path / "nobody.actor.npz")), "nobody.actor.npz", "not found")


# ------------------------------------------------------------------ pose databases
@pytest.fixture(scope="module")
def db_case(body_model, tmp_path_factory):
    """A 24-pose database of M1 (arrays without the checksum) and its actor."""
    from torchtrack.body import Actor
    from torchtrack.body import poses as named_poses
    from torchtrack.track.database import PoseDatabase, PoseSet

    m1 = Actor.benchmark(body_model, "M1")
    g = torch.Generator().manual_seed(0)
    q = named_poses.calibration_pose().expand(24, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(24, q.shape[1] - 6, generator=g)
    db = PoseDatabase.from_poses(body_model, m1, PoseSet(q, torch.zeros(24), torch.zeros(24, dtype=torch.int8)),
                                 index="flat", progress=False)
    p = db.save(tmp_path_factory.mktemp("db") / "ok.posedb.npz")
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "checksum_sha256"}, m1, p


def _nan_pose(v):
    v = v.copy()
    v[3, 7] = np.nan
    return v


DB_CASES = {
    "truncated": (lambda a, p: (save_npz_checked(p, a), p.write_bytes(p.read_bytes()[:2000])), "truncated"),
    "empty": (lambda a, p: p.write_bytes(b""), "empty"),
    "folder": (lambda a, p: p.mkdir(), "is a folder"),
    "missing origins": (lambda a, p: save_npz_checked(p, _edited(a, origins=None)), "lacks array 'origins'"),
    "NaN pose": (lambda a, p: save_npz_checked(p, _edited(a, poses=_nan_pose)), "poses holds 1 NaN/inf"),
    "30 DoF": (lambda a, p: save_npz_checked(p, _edited(a, poses=lambda v: v[:, :30])), r"expected float \(N, 31\)"),
    "rows differ": (lambda a, p: save_npz_checked(p, _edited(a, features=lambda v: v[:-2])), "N = 24 poses"),
    "float sources": (lambda a, p: save_npz_checked(p, _edited(a, source=lambda v: v.astype(np.float32))),
                      "expected integer"),
    "vertex ids out of range": (lambda a, p: save_npz_checked(p, _edited(a, vertex_ids=lambda v: v + 10 ** 6)),
                                "vertex_ids"),
    "bad config JSON": (lambda a, p: save_npz_checked(p, _edited(a, config_json=np.array("{oops"))), "not valid JSON"),
    "no poses": (lambda a, p: save_npz_checked(p, {k: (v[:0] if v.ndim and v.shape[0] == 24 else v)
                                                   for k, v in a.items()}), "holds no poses"),
    "newer format": (lambda a, p: save_npz_checked(p, _edited(a, format_version=np.array(7))), "format 7"),
    "text version": (lambda a, p: save_npz_checked(p, _edited(a, feature_version=np.array("2"))),
                     "expected an integer"),
}


@pytest.mark.parametrize("case", list(DB_CASES))
def test_database_file(case, body_model, db_case, tmp_path):
    from torchtrack.track.database import PoseDatabase

    arrays, actor, _ = db_case
    write, match = DB_CASES[case]
    p = tmp_path / "bad.posedb.npz"
    write(arrays, p)
    _raises(lambda: PoseDatabase.load(p, body_model, actor), "bad.posedb.npz", match, DataFileError)


def test_database_of_another_actor(body_model, db_case):
    from torchtrack.body import Actor
    from torchtrack.track.database import PoseDatabase

    _, _, path = db_case
    _raises(lambda: PoseDatabase.load(path, body_model, Actor.mean(body_model)), path.name, "built for actor 'M1'",
            DataFileError)


# ------------------------------------------------------------------ BVH
BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 0 5
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0
"""

BVH_CASES = {
    "empty": ("", "no MOTION section"),
    "binary garbage": (bytes(range(256)) * 4, "no MOTION section"),
    "truncated hierarchy": (BVH.replace("  }\n}\nMOTION", "MOTION"), "truncated BVH hierarchy"),
    "truncated motion": (BVH.rsplit("\n", 2)[0] + "\n", "declares 2 frames, the file holds 1"),
    "cut frame line": (BVH[:-8] + "\n", "frame 1 has"),
    "NaN value": (BVH.replace("1 2 3 90", "1 2 nan 90"), "NaN or inf"),
    "not a number": (BVH.replace("1 2 3 90", "1 2 x 90"), "not a number"),
    "negative frame count": (BVH.replace("Frames: 2", "Frames: -2"), "must be positive"),
    "zero frame time": (BVH.replace("Frame Time: 0.1", "Frame Time: 0"), "must be positive"),
    "bad channel": (BVH.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"), "unknown channel"),
    "two roots": (BVH.replace("MOTION", "ROOT Other\n{\n OFFSET 0 0 0\n}\nMOTION"), "one ROOT"),
}


@pytest.mark.parametrize("case", list(BVH_CASES))
def test_bvh_file(case, tmp_path):
    from torchtrack.synth.bvh import read_bvh

    content, match = BVH_CASES[case]
    p = tmp_path / "take.bvh"
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    _raises(lambda: read_bvh(p), "take.bvh", match, DataFileError)


def test_bvh_paths(tmp_path):
    from torchtrack.synth.bvh import read_bvh

    assert read_bvh(_write(tmp_path / "ok.bvh", BVH)).motion.shape == (2, 9)
    _raises(lambda: read_bvh(tmp_path / "none.bvh"), "none.bvh", "cannot read", DataFileError)
    (tmp_path / "dir.bvh").mkdir()
    _raises(lambda: read_bvh(tmp_path / "dir.bvh"), "dir.bvh", "cannot read", DataFileError)


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


# ------------------------------------------------------------------ calibrate: a bad frame is an error naming it
def test_calibrate_names_a_bad_frame(tmp_path):
    from torchtrack.cli.calibrate import load_frame

    np.save(tmp_path / "front.npy", _frame1(_mm(), np.nan)[1:2])
    _raises(lambda: load_frame(tmp_path / "front.npy", CAM), "front.npy", "frame 0: .*NaN.*calibration needs")
    seq = write_sequence(tmp_path / "seq", _depth(2), CAM)
    cv2.imwrite(str(seq / "depth" / "000001.png"), np.zeros((H, W), np.uint8))
    assert load_frame(seq, None, 0)[0].shape == (H, W)
    _raises(lambda: load_frame(seq, None, 1), "000001.png", "frame 1: .*8-bit")
    _raises(lambda: load_frame(seq, None, 5), "seq", "frame 5 out of range")
    np.zeros(W * H, "<u2").tofile(tmp_path / "back.raw")
    _raises(lambda: load_frame(tmp_path / "back.raw", CAM), "back.raw", "no depth at all")
    _raises(lambda: load_frame(tmp_path / "nothing.raw", CAM), "nothing.raw", "not found")


# ------------------------------------------------------------------ the CLI: exit 1 and a message, no traceback
def _cli(argv, capsys) -> tuple[int, str]:
    from torchtrack.cli import main

    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_cli_reports_bad_files_without_a_traceback(tmp_path, capsys, body_model, db_case):
    seq = write_sequence(tmp_path / "seq", _depth(2), CAM)
    out = str(tmp_path / "out")
    (tmp_path / "bad.actor.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "bad.posedb.npz").write_bytes(b"")
    cases = [
        (["track", str(tmp_path / "missing"), "--actor", "M1", "--db", "x.npz", "--out", out], "missing.*not found"),
        (["track", str(seq), "--actor", str(tmp_path / "bad.actor.npz"), "--db", "x", "--tracker", "local_only",
          "--out", out], "bad.actor.npz.*truncated"),
        (["track", str(seq), "--actor", "M1", "--db", str(tmp_path / "bad.posedb.npz"), "--out", out],
         "bad.posedb.npz.*empty"),
        (["track", str(seq), "--actor", "M1", "--db", "x", "--camera", str(tmp_path), "--out", out],
         "is a folder, expected a JSON camera file"),
        (["calibrate", str(tmp_path / "nothing.npy"), "--out", out], "nothing.npy.*not found"),
    ]
    for argv, match in cases:
        code, err = _cli(argv, capsys)
        assert code == 1 and re.search(match, err), (argv, err)
    (seq / "camera.json").write_text((seq / "camera.json").read_text().replace('"fx"', '"fxx"'))
    code, err = _cli(["track", str(seq), "--actor", "M1", "--db", "x", "--out", out], capsys)
    assert code == 1 and re.search("camera.json.*did you mean 'fx'", err), err
