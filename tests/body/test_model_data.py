"""The model artifact is verified at load; damaged files give clear errors naming the file."""


import numpy as np
import pytest

from torchtrack.body.model_data import DEFAULT_MODEL_PATH, FORMAT_VERSION, load_body_model_data
from torchtrack.errors import DataFileError
from torchtrack.io_utils import save_npz_checked


def test_artifact_loads_with_expected_shapes():
    d = load_body_model_data()
    P = 6449
    assert d.template.shape == (P, 3) and d.faces.shape[1] == 3
    assert d.shape_basis.shape[0] >= 40 and d.shape_basis.shape[1:] == (P, 3)
    flat = d.shape_basis.reshape(d.shape_basis.shape[0], -1).astype(np.float64)
    assert np.allclose(flat @ flat.T, np.eye(len(flat)), atol=1e-4)  # orthonormal directions
    assert np.all(np.diff(d.shape_std) <= 1e-6)  # sorted by variance
    assert d.actor_names == ("M1", "M2", "M3", "F1", "F2")
    assert d.actor_vertices.shape == (5, P, 3)
    assert len(d.checksum) == 64
    assert DEFAULT_MODEL_PATH.stat().st_size < 15 * 2**20


def test_truncated_artifact_names_the_file(tmp_path):
    bad = tmp_path / "truncated.npz"
    data = DEFAULT_MODEL_PATH.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFileError, match="truncated.npz"):
        load_body_model_data(bad)


def test_corrupted_artifact_fails_checksum(tmp_path):
    with np.load(DEFAULT_MODEL_PATH, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    checksum = arrays.pop("checksum_sha256")
    arrays["template"] = arrays["template"].copy()
    arrays["template"][0, 0] += 0.01
    bad = tmp_path / "corrupted.npz"
    np.savez(bad, checksum_sha256=checksum, **arrays)
    with pytest.raises(DataFileError, match=r"corrupted.npz.*checksum"):
        load_body_model_data(bad)


def test_wrong_version_and_shapes_are_refused(tmp_path):
    with np.load(DEFAULT_MODEL_PATH, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "checksum_sha256"}
    arrays["format_version"] = np.array(FORMAT_VERSION + 1)
    save_npz_checked(tmp_path / "v2.npz", arrays)
    with pytest.raises(DataFileError, match="format version"):
        load_body_model_data(tmp_path / "v2.npz")
    arrays["format_version"] = np.array(FORMAT_VERSION)
    arrays["shape_std"] = arrays["shape_std"][:5]
    save_npz_checked(tmp_path / "short.npz", arrays)
    with pytest.raises(DataFileError, match="shape_std"):
        load_body_model_data(tmp_path / "short.npz")


def test_missing_file_and_not_an_archive(tmp_path):
    with pytest.raises(DataFileError, match="not found"):
        load_body_model_data(tmp_path / "absent.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(DataFileError, match="text.npz"):
        load_body_model_data(tmp_path / "text.npz")


def test_model_path_follows_the_environment(tmp_path, monkeypatch):
    """``$TORCHTRACK_MODEL`` picks the artifact ``BodyModel.load()`` reads; a missing one is an error naming it."""
    from torchtrack.body import BodyModel, model_path

    monkeypatch.delenv("TORCHTRACK_MODEL", raising=False)
    assert model_path() == DEFAULT_MODEL_PATH
    copy = tmp_path / "elsewhere.npz"
    copy.write_bytes(DEFAULT_MODEL_PATH.read_bytes())
    monkeypatch.setenv("TORCHTRACK_MODEL", str(copy))
    assert model_path() == copy
    m = BodyModel.load()
    assert str(m.model_path) == str(copy) and m.num_vertices == 6449
    monkeypatch.setenv("TORCHTRACK_MODEL", str(tmp_path / "missing.npz"))
    with pytest.raises(DataFileError, match="missing.npz"):
        BodyModel.load()
