"""Point cloud files: every format round-trips, and every kind of bad file gives a clear error."""
from __future__ import annotations

import fractions
import json
import subprocess
import sys

import numpy as np
import pytest

from flat_ros.io.files import load_cloud, save_cloud


@pytest.fixture
def points() -> np.ndarray:
    """A small float32-representable cloud, so that every format (KITTI is float32) can be compared exactly."""
    return np.random.default_rng(0).normal(scale=5.0, size=(200, 3)).astype(np.float32).astype(np.float64)


@pytest.mark.parametrize("suffix", [".npy", ".bin", ".ply", ".pcd"])
def test_save_then_load_gives_the_points_back(tmp_path, points, suffix):
    path = tmp_path / f"cloud{suffix}"
    save_cloud(path, points)
    loaded = load_cloud(path)
    assert loaded.dtype == np.float64 and loaded.shape == points.shape
    np.testing.assert_allclose(loaded, points, rtol=0, atol=1e-5)


def test_npy_keeps_float32_and_float64_exactly(tmp_path):
    for dtype in (np.float32, np.float64):
        values = np.random.default_rng(1).random((10, 3)).astype(dtype)
        save_cloud(tmp_path / "c.npy", values)
        assert np.load(tmp_path / "c.npy").dtype == dtype
        np.testing.assert_array_equal(load_cloud(tmp_path / "c.npy"), values.astype(np.float64))


def test_kitti_bin_drops_intensity(tmp_path):
    records = np.array([[1, 2, 3, 0.5], [4, 5, 6, 0.25]], dtype="<f4")
    records.tofile(tmp_path / "000000.bin")
    np.testing.assert_array_equal(load_cloud(tmp_path / "000000.bin"), records[:, :3])


def test_non_finite_points_are_dropped(tmp_path):
    values = np.array([[0, 0, 0], [np.nan, 1, 1], [2, np.inf, 2], [3, 3, 3]], dtype=np.float64)
    np.save(tmp_path / "c.npy", values)
    np.testing.assert_array_equal(load_cloud(tmp_path / "c.npy"), [[0, 0, 0], [3, 3, 3]])
    np.save(tmp_path / "nan.npy", np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="no point with finite coordinates"):
        load_cloud(tmp_path / "nan.npy")
    np.testing.assert_array_equal(load_cloud(tmp_path / "c.npy", keep_non_finite=True), values)
    assert np.isnan(load_cloud(tmp_path / "nan.npy", keep_non_finite=True)).all()


def test_pth_needs_trust_and_then_loads_arrays_and_tensors(tmp_path, points):
    torch = pytest.importorskip("torch")
    torch.save(points.astype(np.float32), tmp_path / "cloud_bin_0.pth")
    torch.save(torch.from_numpy(points), tmp_path / "tensor.pth")
    with pytest.raises(ValueError, match="pickle.*trusted=True"):
        load_cloud(tmp_path / "cloud_bin_0.pth")
    np.testing.assert_array_equal(load_cloud(tmp_path / "cloud_bin_0.pth", trusted=True), points)
    np.testing.assert_array_equal(load_cloud(tmp_path / "tensor.pth", trusted=True), points)


def test_pth_pickled_under_numpy_1_loads(tmp_path, points):
    """The published 3DMatch fragments were pickled with numpy 1.x, which names its array module numpy.core."""
    torch = pytest.importorskip("torch")
    torch.save(points, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)  # a plain pickle stream
    pickled = (tmp_path / "legacy.pth").read_bytes()
    old_name = pickled.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert old_name != pickled
    (tmp_path / "legacy.pth").write_bytes(old_name)
    np.testing.assert_array_equal(load_cloud(tmp_path / "legacy.pth", trusted=True), points)


def test_trusted_pth_still_refuses_arbitrary_objects(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save({"points": [1, 2, 3]}, tmp_path / "dict.pth")
    with pytest.raises(ValueError, match="holds a dict, not an array"):
        load_cloud(tmp_path / "dict.pth", trusted=True)
    torch.save(fractions.Fraction(1, 3), tmp_path / "object.pth")  # picklable, but not on the allow-list
    with pytest.raises(ValueError, match="holds a fractions.Fraction object, which is never loaded"):
        load_cloud(tmp_path / "object.pth", trusted=True)


def test_unknown_extension_and_missing_file(tmp_path):
    (tmp_path / "cloud.xyz").write_text("0 0 0\n")
    with pytest.raises(ValueError, match="unknown point cloud extension '.xyz'"):
        load_cloud(tmp_path / "cloud.xyz")
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_cloud(tmp_path / "absent.npy")
    with pytest.raises(ValueError, match="cannot save extension '.pth'"):
        save_cloud(tmp_path / "c.pth", np.zeros((1, 3)))


@pytest.mark.parametrize("suffix", [".npy", ".bin", ".ply", ".pcd", ".pth"])
def test_empty_file(tmp_path, suffix):
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(ValueError, match="the file is empty"):
        load_cloud(tmp_path / f"empty{suffix}", trusted=True)


@pytest.mark.parametrize("suffix, message", [(".npy", "not a .npy file \\(no .npy header"),
                                             (".ply", "open3d read no points"), (".pcd", "open3d read no points"),
                                             (".pth", "not a readable .pth")])
def test_garbage_content(tmp_path, suffix, message):
    (tmp_path / f"junk{suffix}").write_bytes(b"this is not a point cloud\n" * 4)
    with pytest.raises(ValueError, match=message):
        load_cloud(tmp_path / f"junk{suffix}", trusted=True)


def test_wrong_shapes_and_dtypes(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros(9))
    np.save(tmp_path / "four.npy", np.zeros((3, 4)))
    np.save(tmp_path / "text.npy", np.array([["a", "b", "c"]]))
    np.save(tmp_path / "objects.npy", np.array([[None, 1, 2]], dtype=object), allow_pickle=True)
    np.zeros(5, dtype="<f4").tofile(tmp_path / "short.bin")
    with pytest.raises(ValueError, match="expected an \\(N, 3\\) array of points, got shape \\(9,\\)"):
        load_cloud(tmp_path / "flat.npy")
    with pytest.raises(ValueError, match="got shape \\(3, 4\\) \\(x y z and more columns: save array\\[:, :3\\]\\)"):
        load_cloud(tmp_path / "four.npy")
    with pytest.raises(ValueError, match="a directory, not a point cloud file"):
        load_cloud(tmp_path)
    with pytest.raises(ValueError, match="expected numeric points"):
        load_cloud(tmp_path / "text.npy")
    with pytest.raises(ValueError, match="holds Python objects.*never unpickled") as refused:
        load_cloud(tmp_path / "objects.npy")
    assert "allow_pickle" not in str(refused.value)
    with pytest.raises(ValueError, match="20 bytes is not a whole number of 16-byte KITTI records"):
        load_cloud(tmp_path / "short.bin")


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((4, 2)), np.array([[0, 0, np.nan]]),
                                 np.array([["a", "b", "c"]])])
def test_save_rejects_what_could_not_be_loaded_back(tmp_path, bad):
    with pytest.raises(ValueError, match="points must"):
        save_cloud(tmp_path / "c.npy", bad)
    assert not (tmp_path / "c.npy").exists()


def test_a_shared_real_cloud_loads(real_pairs_dir):
    pair = json.loads((real_pairs_dir / "pairs.json").read_text())[0]
    cloud = load_cloud(real_pairs_dir / pair["source"])
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and cloud.shape[0] > 100 and np.isfinite(cloud).all()


def test_io_imports_without_rclpy_open3d_or_torch():
    heavy = ("rclpy", "sensor_msgs", "open3d", "torch")
    code = f"import sys, flat_ros.io; print([m for m in {heavy!r} if m in sys.modules])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
