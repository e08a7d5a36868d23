"""Torch data sets of registration pairs: 3DMatch/3DLoMatch, KITTI odometry, pairs-format directories, the simulator.

Every data set yields dicts ``{source, target, T_target_source, id, category}``: float32 (N, 3) / (M, 3) tensors, a
float64 (4, 4) tensor mapping source points into the target frame, and two strings. An optional
:class:`~flat_ros.data.augment.Augmentation` is applied with a generator seeded by ``(seed, index)``, so a sample is
a pure function of its index (what exact resume needs) and workers never share random state.
"""
from __future__ import annotations

import pickle
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from flat_ros.data.augment import Augmentation
from flat_ros.data.pairs_format import GT_RIGID_TOL, read_pairs_dir
from flat_ros.data.simulator import simulate_pair
from flat_ros.geometry.transforms import invert_transform, is_rigid
from flat_ros.io.files import load_cloud

Sample = dict[str, Any]


class PairDataset(Dataset, ABC):
    """Base class: subclasses implement ``__len__`` and ``_pair(index)``; this adds augmentation and tensors."""

    def __init__(self, augment: Augmentation | None = None, seed: int = 0) -> None:
        self.augment = augment
        self.seed = int(seed)

    @abstractmethod
    def __len__(self) -> int:
        """Number of pairs."""

    @abstractmethod
    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, str]:
        """(source, target, T_target_source, id, category) of pair ``index``, before augmentation."""

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self):
            raise IndexError(f"{type(self).__name__}: index {index} out of range for {len(self)} pairs")
        source, target, T, pair_id, category = self._pair(index)
        if self.augment is not None:
            source, target, T = self.augment(source, target, T, np.random.default_rng([self.seed, index]))
        return {"source": torch.from_numpy(np.ascontiguousarray(source, dtype=np.float32)),
                "target": torch.from_numpy(np.ascontiguousarray(target, dtype=np.float32)),
                "T_target_source": torch.from_numpy(np.asarray(T, dtype=np.float64).copy()),
                "id": pair_id, "category": category}


def _checked_transform(T: np.ndarray, where: str) -> np.ndarray:
    """A 4x4 float64 rigid transform, or ValueError naming ``where``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not is_rigid(T, tol=GT_RIGID_TOL):
        raise ValueError(f"{where}: the ground truth is not a finite rigid 4x4 transform")
    return T


# ---------------------------------------------------------------------------------------------------- pairs format

class PairsDirDataset(PairDataset):
    """The pairs of a pairs-format directory (DATA.md); ``trusted`` lets .pth pickles be read."""

    def __init__(self, directory: str | Path, trusted: bool = False, augment: Augmentation | None = None,
                 seed: int = 0) -> None:
        super().__init__(augment, seed)
        self.records = read_pairs_dir(directory)
        self.trusted = trusted

    def __len__(self) -> int:
        return len(self.records)

    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, str]:
        record = self.records[index]
        source, target = record.load(self.trusted)
        return source, target, record.T_target_source, record.id, record.category


# ---------------------------------------------------------------------------------------------------- simulator

class SimulatorDataset(PairDataset):
    """Pairs generated on the fly by :func:`~flat_ros.data.simulator.simulate_pair`, one per seed in ``seeds``."""

    def __init__(self, kind: str, seeds: Sequence[int], overlap_range: tuple[float, float] = (0.1, 0.9),
                 augment: Augmentation | None = None, seed: int = 0, **simulator_options: Any) -> None:
        super().__init__(augment, seed)
        if kind not in ("indoor", "outdoor"):
            raise ValueError(f"SimulatorDataset: kind must be 'indoor' or 'outdoor', got {kind!r}")
        self.kind = kind
        self.seeds = [int(s) for s in seeds]
        self.overlap_range = tuple(overlap_range)
        self.simulator_options = simulator_options

    def __len__(self) -> int:
        return len(self.seeds)

    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, str]:
        pair = simulate_pair(self.kind, self.seeds[index], self.overlap_range, **self.simulator_options)
        return pair.source, pair.target, pair.T_target_source, pair.id, pair.category


# ---------------------------------------------------------------------------------------------------- 3DMatch

class _MetadataUnpickler(pickle.Unpickler):
    """An unpickler that rebuilds only plain containers, numbers, strings and numpy arrays.

    Metadata pickles hold lists of dicts of arrays; refusing every other global means a crafted file cannot run
    code, so these need no ``trusted`` flag (the fragments, full torch pickles, do).
    """

    _ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"),
                ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar")}

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._ALLOWED:
            # numpy 1.x pickles name numpy.core, numpy 2 numpy._core; both resolve to the installed module.
            return getattr(np, name) if module == "numpy" else getattr(_numpy_multiarray(), name)
        if module == "numpy.dtypes" and name.endswith("DType"):
            import numpy.dtypes
            return getattr(numpy.dtypes, name)
        raise pickle.UnpicklingError(f"metadata pickle refers to {module}.{name}, which is not allowed "
                                     f"(only numpy arrays and plain Python values are)")


def _numpy_multiarray() -> Any:
    """numpy's multiarray module under its numpy 2 name, or its numpy 1 name."""
    try:
        import numpy._core.multiarray as multiarray
    except ImportError:  # numpy 1.x
        import numpy.core.multiarray as multiarray
    return multiarray


def read_metadata_pickle(path: str | Path) -> list[dict[str, Any]]:
    """The entries of a Predator/GeoTransformer metadata pickle (a list of dicts), read without running code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such metadata pickle")
    with open(path, "rb") as handle:
        try:
            entries = _MetadataUnpickler(handle).load()
        except (pickle.UnpicklingError, EOFError, AttributeError, ValueError) as error:
            raise ValueError(f"{path}: not a readable metadata pickle ({error})") from None
    required = ("pcd0", "pcd1", "rotation", "translation", "overlap", "scene_name", "frag_id0", "frag_id1")
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a list of pair dicts, got {type(entries).__name__}")
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: entry {index} is a {type(entry).__name__}, not a dict")
        missing = [key for key in required if key not in entry]
        if missing:
            raise ValueError(f"{path}: entry {index} lacks keys {missing}")
    return entries


class ThreeDMatchDataset(PairDataset):
    """3DMatch / 3DLoMatch pairs in the Predator/GeoTransformer layout.

    ``metadata_pickle`` (default ``root/metadata/<split>.pkl``) lists ``pcd0`` (target) and ``pcd1`` (source)
    fragment paths relative to ``root`` or ``root/data``, with ``rotation``/``translation`` mapping source to target.
    A fragment is read from a converted ``.npy`` next to its ``.pth`` when there is one (see
    :func:`convert_3dmatch_fragments`); a ``.pth`` itself is a pickle and is read only with ``trusted=True``.
    """

    def __init__(self, root: str | Path, split: str, metadata_pickle: str | Path | None = None,
                 trusted: bool = False, augment: Augmentation | None = None, seed: int = 0) -> None:
        super().__init__(augment, seed)
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"ThreeDMatchDataset: root {self.root} is not a directory")
        self.split = split
        self.trusted = trusted
        self.entries = read_metadata_pickle(metadata_pickle or self.root / "metadata" / f"{split}.pkl")

    def __len__(self) -> int:
        return len(self.entries)

    def fragment_path(self, relative: str) -> Path:
        """Where a metadata fragment path lives: a sibling .npy wins over the .pth, ``root`` over ``root/data``."""
        for base in (self.root, self.root / "data"):
            path = base / relative
            if path.with_suffix(".npy").is_file():
                return path.with_suffix(".npy")
            if path.is_file():
                return path
        raise FileNotFoundError(f"ThreeDMatchDataset: fragment {relative} not found under {self.root} or "
                                f"{self.root / 'data'}")

    def _load(self, relative: str) -> np.ndarray:
        path = self.fragment_path(relative)
        if path.suffix == ".pth" and not self.trusted:
            raise ValueError(f"{path}: 3DMatch .pth fragments are pickles that can run code when loaded; pass "
                             f"trusted=True if you trust these files, or convert them once to .npy with "
                             f"convert_3dmatch_fragments(root, trusted=True)")
        return load_cloud(path, trusted=self.trusted).astype(np.float32)

    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, str]:
        entry = self.entries[index]
        T = np.eye(4)
        T[:3, :3] = np.asarray(entry["rotation"], dtype=np.float64).reshape(3, 3)
        T[:3, 3] = np.asarray(entry["translation"], dtype=np.float64).reshape(3)
        pair_id = f"{entry['scene_name']}/{entry['frag_id1']}_{entry['frag_id0']}"
        T = _checked_transform(T, f"ThreeDMatchDataset pair {pair_id}")
        return (self._load(entry["pcd1"]), self._load(entry["pcd0"]), T, pair_id,
                f"indoor-3dmatch-{self.split}")


def convert_3dmatch_fragments(root: str | Path, trusted: bool = False) -> int:
    """Write a ``.npy`` next to every ``.pth`` fragment under ``root`` (one-off; later loads need no trust).

    Returns how many files were written. Refuses unless ``trusted``: converting means unpickling every file once.
    """
    if not trusted:
        raise ValueError("convert_3dmatch_fragments: .pth files are pickles that can run code; call with "
                         "trusted=True only for files whose source you trust")
    written = 0
    for path in sorted(Path(root).rglob("*.pth")):
        np.save(path.with_suffix(".npy"), load_cloud(path, trusted=True).astype(np.float32))
        written += 1
    return written


@dataclass
class GtLogEntry:
    """One block of a 3DMatch gt.log: ``T`` moves fragment ``j`` (source) onto fragment ``i`` (target)."""

    i: int
    j: int
    num_fragments: int
    T_target_source: np.ndarray


def _read_blocks(path: Path, rows: int) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """Blocks of a header line "i j n" followed by ``rows`` lines of ``rows`` numbers (gt.log: 4, gt.info: 6)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    lines = [line.split() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if len(lines) % (rows + 1):
        raise ValueError(f"{path}: {len(lines)} lines is not a whole number of {rows + 1}-line blocks")
    blocks = []
    for start in range(0, len(lines), rows + 1):
        header, body = lines[start], lines[start + 1:start + rows + 1]
        try:
            i, j, n = (int(v) for v in header)
            matrix = np.array([[float(v) for v in row] for row in body])
        except ValueError:
            raise ValueError(f"{path}: block at line {start + 1} is malformed (want 'i j n' and {rows} rows of "
                             f"{rows} numbers)") from None
        if matrix.shape != (rows, rows) or not np.isfinite(matrix).all():
            raise ValueError(f"{path}: block at line {start + 1} needs a finite {rows}x{rows} matrix")
        blocks.append(((i, j, n), matrix))
    return blocks


def read_gt_log(path: str | Path) -> list[GtLogEntry]:
    """A scene's gt.log: one entry per evaluated fragment pair (the official recall keeps only j > i + 1)."""
    path = Path(path)
    return [GtLogEntry(i, j, n, _checked_transform(T, f"{path}: pair ({i}, {j})"))
            for (i, j, n), T in _read_blocks(path, 4)]


def read_gt_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """A scene's gt.info: the 6x6 information matrix of each pair (i, j), for the official RMSE-based recall."""
    return {(i, j): matrix for (i, j, _), matrix in _read_blocks(Path(path), 6)}


# ---------------------------------------------------------------------------------------------------- KITTI

KITTI_SPLITS = {"train": ["00", "01", "02", "03", "04", "05"], "val": ["06", "07"], "test": ["08", "09", "10"]}


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses from a KITTI poses file (12 numbers a line, row-major 3x4)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such KITTI poses file")
    try:
        rows = np.loadtxt(path, ndmin=2)
    except ValueError as error:
        raise ValueError(f"{path}: not a KITTI poses file ({error})") from None
    if rows.shape[1] != 12 or not np.isfinite(rows).all():
        raise ValueError(f"{path}: each line must hold 12 finite numbers, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_kitti_calib_tr(path: str | Path) -> np.ndarray:
    """The 4x4 velodyne -> camera-0 transform ``Tr`` from a KITTI odometry calib.txt."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such KITTI calib file")
    for line in path.read_text(encoding="utf-8").splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            numbers = np.array(values.split(), dtype=np.float64)
            if numbers.shape != (12,):
                raise ValueError(f"{path}: Tr must have 12 numbers, got {numbers.size}")
            Tr = np.eye(4)
            Tr[:3, :4] = numbers.reshape(3, 4)
            return _checked_transform(Tr, f"{path}: Tr")
    raise ValueError(f"{path}: no 'Tr:' line")


def select_kitti_pairs(positions: np.ndarray, frames: Sequence[int], min_distance: float) -> list[tuple[int, int]]:
    """Pairs (i, j), j > i, chained along the drive: from frame i, the first later frame at least ``min_distance``
    metres away, then again from j. ``positions`` is indexed by frame number; ``frames`` lists the usable ones."""
    frames = np.sort(np.asarray(frames, dtype=int))
    pairs = []
    k = 0
    while k < len(frames) - 1:
        i = int(frames[k])
        distances = np.linalg.norm(positions[frames[k + 1:]] - positions[i], axis=1)
        far = np.flatnonzero(distances >= min_distance)
        if len(far) == 0:
            break
        k += 1 + int(far[0])
        pairs.append((i, int(frames[k])))
    return pairs


class KittiOdometryDataset(PairDataset):
    """KITTI odometry pairs: ``root/sequences/<seq>/velodyne/<frame>.bin``, ``root/poses/<seq>.txt`` and
    ``root/sequences/<seq>/calib.txt``, split 00-05 train / 06-07 val / 08-10 test, frames >= ``min_distance`` apart.

    Pair (i, j) has target = scan i and source = scan j, and the ground truth is
    ``T_target_source = Tr^-1 pose_i^-1 pose_j Tr`` (LiDAR j -> camera j -> world -> camera i -> LiDAR i). KITTI's
    poses are not exact, so the community refines them with ICP: ``refine_with_icp=True`` runs open3d
    point-to-point ICP from that transform on 0.3 m voxelised scans (memoised per pair).
    """

    def __init__(self, root: str | Path, split: str = "train", min_distance: float = 10.0,
                 sequences: Sequence[str] | None = None, refine_with_icp: bool = False,
                 augment: Augmentation | None = None, seed: int = 0) -> None:
        super().__init__(augment, seed)
        self.root = Path(root)
        if sequences is None:
            if split not in KITTI_SPLITS:
                raise ValueError(f"KittiOdometryDataset: split must be one of {sorted(KITTI_SPLITS)}, got {split!r}")
            sequences = KITTI_SPLITS[split]
        if not min_distance > 0:
            raise ValueError(f"KittiOdometryDataset: min_distance must be positive, got {min_distance}")
        self.split = split
        self.refine_with_icp = refine_with_icp
        self._refined: dict[int, np.ndarray] = {}
        self.pairs: list[tuple[str, int, int, np.ndarray]] = []
        found = 0
        for seq in sequences:
            velodyne = self.root / "sequences" / seq / "velodyne"
            if not velodyne.is_dir():
                continue
            found += 1
            poses = read_kitti_poses(self.root / "poses" / f"{seq}.txt")
            Tr = read_kitti_calib_tr(self.root / "sequences" / seq / "calib.txt")
            frames = [int(p.stem) for p in velodyne.glob("*.bin") if p.stem.isdigit()]
            if frames and max(frames) >= len(poses):
                raise ValueError(f"KITTI sequence {seq}: frame {max(frames)} has no pose ({len(poses)} poses)")
            lidar_poses = poses @ Tr
            for i, j in select_kitti_pairs(lidar_poses[:, :3, 3], frames, min_distance):
                T = invert_transform(lidar_poses[i]) @ lidar_poses[j]
                self.pairs.append((seq, i, j, T))
        if found == 0:
            raise FileNotFoundError(f"KittiOdometryDataset: none of the sequences {list(sequences)} has a velodyne "
                                    f"directory under {self.root / 'sequences'}")

    def __len__(self) -> int:
        return len(self.pairs)

    def _scan(self, seq: str, frame: int) -> np.ndarray:
        return load_cloud(self.root / "sequences" / seq / "velodyne" / f"{frame:06d}.bin").astype(np.float32)

    def _pair(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, str]:
        seq, i, j, T = self.pairs[index]
        target, source = self._scan(seq, i), self._scan(seq, j)
        if self.refine_with_icp:
            if index not in self._refined:
                self._refined[index] = _icp_refine(source, target, T)
            T = self._refined[index]
        return source, target, T, f"kitti-{seq}-{i:06d}-{j:06d}", f"outdoor-kitti-{self.split}"


def _icp_refine(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, voxel: float = 0.3,
                max_distance: float = 0.6) -> np.ndarray:
    """Point-to-point ICP (open3d) from ``T_init`` on voxelised clouds: the usual KITTI ground-truth clean-up."""
    import open3d as o3d

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        return pcd.voxel_down_sample(voxel)

    result = o3d.pipelines.registration.registration_icp(
        cloud(source), cloud(target), max_distance, T_init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50))
    return np.asarray(result.transformation, dtype=np.float64)
