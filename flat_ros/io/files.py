"""Point cloud files -> ``(N, 3)`` float64 arrays, and back, with one clear error for each way a file can be wrong.

Formats, chosen by extension: ``.ply`` and ``.pcd`` (through open3d), ``.npy`` (an ``(N, 3)`` numeric array,
never unpickled), KITTI ``.bin`` (raw little-endian float32 x y z intensity records) and the ``.pth`` fragments of
the 3DMatch preprocessing (a torch pickle, so read only when the caller declares the file ``trusted``).
Points with a non-finite coordinate are dropped, as the PointCloud2 reader does; a file left with no point is an
error.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

OPEN3D_SUFFIXES = (".ply", ".pcd")
LOAD_SUFFIXES = (".npy", ".bin", ".pth") + OPEN3D_SUFFIXES
SAVE_SUFFIXES = (".npy", ".bin") + OPEN3D_SUFFIXES
_KITTI_RECORD = np.dtype("<f4")  # x y z intensity, 4 values per point


def load_cloud(path: str | Path, trusted: bool = False, keep_non_finite: bool = False) -> np.ndarray:
    """Read the points of ``path`` as an ``(N, 3)`` float64 array (N >= 1, all finite).

    Raises ``FileNotFoundError`` when the file does not exist and ``ValueError`` for an unknown extension, an
    empty or unreadable file, a wrong shape or dtype, a ``.pth`` without ``trusted=True``, or no finite point.
    ``keep_non_finite``: keep the rows with a NaN or infinite coordinate, and a cloud with no finite point at all,
    for a registrar to count and drop (``flat-ros register``: its result then says how many were dropped, or that
    none was left, instead of the command stopping with an error).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if path.is_dir():
        raise ValueError(f"{path}: a directory, not a point cloud file")
    if suffix not in LOAD_SUFFIXES:
        raise ValueError(f"{path}: unknown point cloud extension {path.suffix!r}; known: {', '.join(LOAD_SUFFIXES)}")
    if suffix == ".pth" and not trusted:
        raise ValueError(f"{path}: a .pth file is a Python pickle, and unpickling can run arbitrary code; load it "
                         f"with trusted=True (flat-ros: --trusted) only if you trust its source, or convert it once "
                         f"to .npy")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: the file is empty")
    readers = {".npy": _read_npy, ".bin": _read_kitti_bin, ".pth": _read_pth}
    points = readers.get(suffix, _read_open3d)(path)
    return _finite_xyz(points, path, drop=not keep_non_finite)


def save_cloud(path: str | Path, points: np.ndarray) -> None:
    """Write an ``(N, 3)`` array of finite points (N >= 1) to ``path`` in the format its extension names.

    ``.npy`` keeps float32 points float32 and stores anything else as float64; ``.bin`` writes KITTI records with
    intensity 0; ``.ply``/``.pcd`` go through open3d. ``.pth`` is not written: we do not produce pickles.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SAVE_SUFFIXES:
        raise ValueError(f"{path}: cannot save extension {path.suffix!r}; known: {', '.join(SAVE_SUFFIXES)}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0 or points.dtype.kind not in "iuf":
        raise ValueError(f"points must be a non-empty numeric (N, 3) array, got shape {points.shape} "
                         f"dtype {points.dtype}")
    if not np.isfinite(points).all():
        raise ValueError("points must all be finite to be saved")
    if suffix == ".npy":
        with path.open("wb") as file:  # a file object: np.save would append ".npy" to a name ending ".NPY"
            np.save(file, points if points.dtype == np.float32 else points.astype(np.float64))
    elif suffix == ".bin":
        records = np.zeros((points.shape[0], 4), dtype=_KITTI_RECORD)
        records[:, :3] = points
        records.tofile(path)
    else:
        _write_open3d(path, points)


#: The first bytes of every ``.npy`` file.
NPY_MAGIC = b"\x93NUMPY"


def _read_npy(path: Path) -> np.ndarray:
    """Read an ``.npy`` array, refusing object arrays (they would need unpickling). numpy reads a file without the
    ``.npy`` header as a pickle and suggests ``allow_pickle``: this says what the file is not instead."""
    with path.open("rb") as handle:
        if handle.read(len(NPY_MAGIC)) != NPY_MAGIC:
            raise ValueError(f"{path}: not a .npy file (no .npy header; numpy.save writes one)")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        if "pickle" in str(error):
            raise ValueError(f"{path}: holds Python objects, not an array of numbers; objects are never "
                             "unpickled") from None
        raise ValueError(f"{path}: not a readable .npy array of numbers ({error})") from None


def _read_kitti_bin(path: Path) -> np.ndarray:
    """KITTI velodyne records: float32 x y z intensity; the intensity is dropped."""
    size = path.stat().st_size
    record_bytes = 4 * _KITTI_RECORD.itemsize
    if size % record_bytes:
        raise ValueError(f"{path}: {size} bytes is not a whole number of {record_bytes}-byte KITTI records "
                         f"(float32 x y z intensity)")
    try:
        records = np.fromfile(path, dtype=_KITTI_RECORD)
    except OSError as error:
        raise ValueError(f"{path}: not readable ({error})") from None
    return records.reshape(-1, 4)[:, :3]


def _read_pth(path: Path) -> np.ndarray:
    """Read a 3DMatch ``.pth`` fragment: a torch-saved numpy array or tensor of points.

    Even for trusted files the unpickler only accepts torch's tensor types and numpy arrays of float32/float64.
    """
    import torch

    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy 1.x
        from numpy.core.multiarray import _reconstruct
    # Files pickled under numpy 1.x name the array constructor numpy.core..., under numpy 2 numpy._core...
    allowed = [np.ndarray, np.dtype, np.dtypes.Float32DType, np.dtypes.Float64DType,
               (_reconstruct, "numpy.core.multiarray._reconstruct"),
               (_reconstruct, "numpy._core.multiarray._reconstruct")]
    try:
        with torch.serialization.safe_globals(allowed):
            content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many unrelated types for a bad pickle; all mean "unreadable"
        refused = re.search(r"GLOBAL (\S+) was not an allowed global", str(error))
        reason = (f"it holds a {refused.group(1)} object, which is never loaded" if refused
                  else f"corrupt or not written by torch.save: {type(error).__name__}")
        raise ValueError(f"{path}: not a readable .pth array of points ({reason})") from None
    if isinstance(content, torch.Tensor):
        return content.detach().numpy()
    if isinstance(content, np.ndarray):
        return content
    raise ValueError(f"{path}: the .pth file holds a {type(content).__name__}, not an array of points")


def _read_open3d(path: Path) -> np.ndarray:
    """``.ply``/``.pcd`` points through open3d, which reports failure only as an empty cloud."""
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points)
    if points.shape[0] == 0:
        raise ValueError(f"{path}: open3d read no points (the file holds no vertices or is not a valid "
                         f"{path.suffix.lower()} file)")
    return points


def _write_open3d(path: Path, points: np.ndarray) -> None:
    """Write ``.ply``/``.pcd`` through open3d, which signals failure by returning False."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise ValueError(f"{path}: open3d could not write the file")


def _finite_xyz(points: np.ndarray, path: Path, drop: bool = True) -> np.ndarray:
    """Check shape and dtype; with ``drop``, drop points with a non-finite coordinate and insist on at least one."""
    if points.ndim != 2 or points.shape[1] != 3:
        extra = (" (x y z and more columns: save array[:, :3])" if points.ndim == 2 and points.shape[1] > 3
                 else "")
        raise ValueError(f"{path}: expected an (N, 3) array of points, got shape {points.shape}{extra}")
    if points.dtype.kind not in "iuf":
        raise ValueError(f"{path}: expected numeric points, got dtype {points.dtype}")
    points = points.astype(np.float64)
    if not drop:
        return points
    points = points[np.isfinite(points).all(axis=1)]
    if points.shape[0] == 0:
        raise ValueError(f"{path}: the file holds no point with finite coordinates")
    return points
