"""``flat-ros benchmark`` end to end on a tiny pairs directory written from open3d mesh scenes, and on real pairs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from flat_ros.cli import main
from flat_ros.data.simulator import simulate_pair
from flat_ros.evaluation.benchmark import (PairRecord, PairSpec, RansacSettings, load_pairs, rotated_cases,
                                           rotation_bins, score_result, select_category, summary_markdown,
                                           uniform_rotation)
from flat_ros.evaluation.metrics import (ROTATION_BINS_DEG, recall_by_bin, registration_rmse, rotation_angle_deg,
                                         rre_deg, rte, yaw_deg)
from flat_ros.geometry.overlap import overlap_ratio, overlap_ratios
from flat_ros.geometry.transforms import apply_transform, axis_angle_to_matrix, invert_transform, make_transform
from flat_ros.registration.result import Correspondences, RegistrationResult

KEYS = {"id", "method", "T_target_source", "seconds", "rre", "rte", "rmse", "success", "inlier_ratio", "fitness",
        "fitness_gt", "ambiguous", "source_heading_deg", "input_scale"}


def _terrain_mesh(rng: np.random.Generator, size: float = 3.0, cells: int = 60) -> o3d.geometry.TriangleMesh:
    """A bumpy height field (random Gaussian hills and hollows) as a triangle mesh."""
    x, y = np.meshgrid(np.linspace(0, size, cells + 1), np.linspace(0, size, cells + 1), indexing="ij")
    z = np.zeros_like(x)
    for _ in range(25):
        centre, width, height = rng.uniform(0, size, 2), rng.uniform(0.1, 0.4), rng.uniform(-0.3, 0.3)
        z += height * np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * width ** 2))
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    corner = (np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None, :]).ravel()
    triangles = np.concatenate([np.stack([corner, corner + cells + 1, corner + 1], axis=1),
                                np.stack([corner + 1, corner + cells + 1, corner + cells + 2], axis=1)])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))


def _scene_points(seed: int, count: int = 12000) -> np.ndarray:
    """Points sampled uniformly (by area, with our own generator) from a terrain with a few objects on it."""
    rng = np.random.default_rng(seed)
    scene = _terrain_mesh(rng)
    for mesh, offset in ((o3d.geometry.TriangleMesh.create_box(0.4, 0.3, 0.5), (0.5, 0.6, 0.2)),
                         (o3d.geometry.TriangleMesh.create_cylinder(0.1, 0.6), (2.0, 2.2, 0.4)),
                         (o3d.geometry.TriangleMesh.create_sphere(0.2), (1.4, 1.0, 0.4))):
        scene += mesh.translate(offset)
    corners = np.asarray(scene.vertices)[np.asarray(scene.triangles)]            # (T, 3, 3)
    areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    chosen = corners[rng.choice(len(corners), size=count, p=areas / areas.sum())]
    u, v = rng.random((2, count, 1))
    flip = (u + v) > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    return chosen[:, 0] + u * (chosen[:, 1] - chosen[:, 0]) + v * (chosen[:, 2] - chosen[:, 0])


def _write_pairs(directory: Path) -> dict[str, np.ndarray]:
    """Two pairs from overlapping crops of one scene: a small motion (ICP can solve it) and a large one."""
    points = _scene_points(0)
    crops = {"a": points[points[:, 0] < 2.2], "b": points[points[:, 0] > 0.8]}
    (directory / "clouds").mkdir()
    motions = {"small": make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, 0.05])), np.array([0.04, 0, 0])),
               "large": make_transform(axis_angle_to_matrix(np.array([0.3, -0.2, 2.0])), np.array([1.0, -2.0, 0.5]))}
    entries, truth = [], {}
    for name, motion in motions.items():
        # the source is expressed in a sensor frame moved by ``motion``; the target stays in the scene frame
        source = apply_transform(invert_transform(motion), crops["a"]).astype(np.float32)
        np.save(directory / "clouds" / f"{name}_source.npy", source)
        np.save(directory / "clouds" / f"{name}_target.npy", crops["b"].astype(np.float32))
        entries.append({"id": name, "category": "indoor-synthetic", "source": f"clouds/{name}_source.npy",
                        "target": f"clouds/{name}_target.npy", "T_target_source": motion.tolist()})
        truth[name] = motion
    (directory / "pairs.json").write_text(json.dumps(entries))
    return truth


def test_benchmark_fpfh_with_baselines_writes_records(tmp_path, capsys):
    truth = _write_pairs(tmp_path)
    out = tmp_path / "records.json"
    code = main(["benchmark", str(tmp_path), "--preset", "indoor", "--method", "fpfh_ransac", "--baselines",
                 "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    assert "| fpfh_ransac | 2 |" in printed and "| icp | 2 |" in printed and "### Per category" in printed
    assert "| kiss_matcher | 2 |" in printed and "### Misses" in printed
    records = json.loads(out.read_text())
    expected = [(pair, method) for pair in ("large", "small") for method in ("fpfh_ransac", "icp", "kiss_matcher")]
    assert sorted((r["id"], r["method"]) for r in records) == expected
    source = {name: np.load(tmp_path / "clouds" / f"{name}_source.npy").astype(float) for name in truth}
    for record in records:
        assert KEYS <= record.keys()
        T = np.asarray(record["T_target_source"])
        T_gt = truth[record["id"]]
        assert T.shape == (4, 4) and record["seconds"] > 0
        assert record["rre"] == pytest.approx(rre_deg(T, T_gt), abs=1e-6)
        assert record["rte"] == pytest.approx(rte(T, T_gt), abs=1e-6)
        assert record["rmse"] == pytest.approx(registration_rmse(T, T_gt, source[record["id"]]), abs=1e-6)
        assert record["success"] == (record["rmse"] < 0.2)
    by_key = {(r["id"], r["method"]): r for r in records}
    assert by_key[("small", "fpfh_ransac")]["success"] and by_key[("large", "fpfh_ransac")]["success"]
    assert by_key[("large", "fpfh_ransac")]["inlier_ratio"] > 0.5
    assert by_key[("small", "icp")]["success"] and not by_key[("large", "icp")]["success"]
    assert by_key[("small", "icp")]["inlier_ratio"] is None


def test_sampled_scores_of_putative_correspondences():
    """Top-k by score: good matches score high, so small budgets have higher IR and still register."""
    rng = np.random.default_rng(0)
    T_gt = make_transform(axis_angle_to_matrix(np.array([0.1, 0.4, -0.3])), np.array([0.5, 0.2, -0.1]))
    source = rng.uniform(-2, 2, size=(3000, 3))
    target = apply_transform(T_gt, source) + rng.normal(scale=0.01, size=source.shape)
    scores = rng.uniform(0.5, 1.0, size=len(source))
    outliers = rng.random(len(source)) < 0.7
    target[outliers] = rng.uniform(-2, 2, size=(outliers.sum(), 3))
    scores[outliers] = rng.uniform(0.0, 0.6, size=outliers.sum())
    result = RegistrationResult(T_target_source=T_gt, correspondences=Correspondences(source, target, scores),
                                inlier_mask=~outliers, inlier_rmse=0.01, timings={"all": 1.0}, device="cpu",
                                method="flat")
    pair = PairSpec("synthetic", "indoor-synthetic", Path("s.npy"), Path("t.npy"), T_gt)
    record = score_result(pair, source, target, result, 1.0, samples=(2500, 250),
                          ransac=RansacSettings(0.05, 5000, 0.999))
    assert record.inlier_ratio == pytest.approx(np.mean(~outliers), abs=0.01)
    ir_many, ok_many = record.sampled[2500]
    ir_few, ok_few = record.sampled[250]
    assert ir_few > 0.9 > ir_many > record.inlier_ratio
    assert ok_few and ok_many and record.success
    failed = score_result(pair, source, target, RegistrationResult.failed("no matches", "flat"), 0.5,
                          samples=(2500, 250), ransac=RansacSettings(0.05, 5000, 0.999))
    assert failed.inlier_ratio == 0.0 and failed.sampled == {2500: (0.0, False), 250: (0.0, False)}
    assert not failed.success and failed.status == "failed"
    table = summary_markdown([record, failed], "synthetic", samples=(2500, 250))
    assert "| flat | 2 | " in table and "| flat | RR (%) | 50.0 | 50.0 |" in table
    assert f"| flat | IR (%) | {50 * ir_many:.1f} | {50 * ir_few:.1f} |" in table


def test_load_pairs_reports_bad_entries(tmp_path):
    (tmp_path / "pairs.json").write_text(json.dumps([{"id": "x", "category": "indoor", "source": "a.npy"}]))
    with pytest.raises(ValueError, match="needs the keys"):
        load_pairs(tmp_path)
    np.save(tmp_path / "a.npy", np.zeros((5, 3), dtype=np.float32))
    entry = {"id": "x", "category": "indoor", "source": "a.npy", "target": "missing.npy",
             "T_target_source": np.eye(4).tolist()}
    (tmp_path / "pairs.json").write_text(json.dumps([entry]))
    with pytest.raises(FileNotFoundError, match="missing.npy"):
        load_pairs(tmp_path)
    entry.update(target="a.npy", T_target_source=(2 * np.eye(4)).tolist())
    (tmp_path / "pairs.json").write_text(json.dumps([entry]))
    with pytest.raises(ValueError, match="rigid"):
        load_pairs(tmp_path)


def test_benchmark_markdown_is_not_interleaved_with_open3d_warnings(tmp_path, capfd):
    """On this 13 %-overlap simulator pair FPFH's mutual filter keeps 50 matches and open3d prints a fallback
    warning from C++ on stdout (not through Python's sys.stdout), where it used to land inside the markdown."""
    pair = simulate_pair("indoor", 600022, (0.1, 0.9))
    (tmp_path / "clouds").mkdir()
    np.save(tmp_path / "clouds" / "source.npy", pair.source.astype(np.float32))
    np.save(tmp_path / "clouds" / "target.npy", pair.target.astype(np.float32))
    (tmp_path / "pairs.json").write_text(json.dumps([{
        "id": "low_overlap", "category": "indoor-synthetic", "source": "clouds/source.npy",
        "target": "clouds/target.npy", "T_target_source": np.asarray(pair.T_target_source).tolist()}]))
    assert main(["benchmark", str(tmp_path), "--method", "fpfh_ransac"]) == 0
    printed = capfd.readouterr().out
    assert printed.startswith("## flat-ros benchmark") and "| fpfh_ransac | 1 |" in printed
    assert "Open3D" not in printed


def test_benchmark_on_real_pairs_with_fpfh(real_pairs_dir, tmp_path, capsys):
    out = tmp_path / "real.json"
    assert main(["benchmark", str(real_pairs_dir), "--method", "fpfh_ransac", "--limit", "2",
                 "--out", str(out)]) == 0
    assert "| fpfh_ransac | 2 |" in capsys.readouterr().out
    pairs = {pair.id: pair for pair in load_pairs(real_pairs_dir, limit=2)}
    records = json.loads(out.read_text())
    assert len(records) == 2
    for record in records:
        T = np.asarray(record["T_target_source"])
        assert record["rre"] == pytest.approx(rre_deg(T, pairs[record["id"]].T_target_source), abs=1e-6)
        assert record["success"] == (record["rmse"] < 0.2)
        assert 0.0 <= record["inlier_ratio"] <= 1.0


def _two_walls(rng: np.random.Generator, with_cabinet: bool) -> np.ndarray:
    """Points on two parallel walls 4 m apart (symmetric under a half turn about the vertical axis through the
    middle), optionally with a cabinet against one of them that breaks the symmetry."""
    wall = np.stack([rng.uniform(-3, 3, 4000), np.full(4000, 2.0), rng.uniform(0, 2.5, 4000)], axis=1)
    points = [wall, wall * [1, -1, 1]]
    if with_cabinet:
        points.append(np.stack([rng.uniform(0, 1, 1500), rng.uniform(1.5, 2.0, 1500), rng.uniform(0, 1, 1500)], 1))
    return np.concatenate(points)


@pytest.mark.parametrize("with_cabinet, ambiguous", [(False, True), (True, False)])
def test_a_miss_is_ambiguous_only_when_the_wrong_pose_fits_as_well(with_cabinet: bool, ambiguous: bool) -> None:
    """The half turn of a symmetric pair of walls maps the source onto the target as well as the truth does: that
    miss is counted ambiguous; with a cabinet on one wall the turned estimate leaves it hanging in free space (its
    fitness drops below the truth's) and the same miss is the method's own. Fitness is scored at the protocol's
    inlier threshold, so the truth of a noise-free pair fits every point."""
    cloud = _two_walls(np.random.default_rng(3), with_cabinet)
    T_gt = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, 0.3])), np.array([0.4, -0.2, 0.0]))
    source, target = cloud, apply_transform(T_gt, cloud)
    half_turn = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, np.pi])), np.zeros(3))
    empty = Correspondences(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    wrong = RegistrationResult(T_target_source=T_gt @ half_turn, correspondences=empty, inlier_mask=np.zeros(0, bool),
                               inlier_rmse=0.0, timings={}, device="cpu", method="fpfh_ransac")
    pair = PairSpec("walls", "indoor-synthetic", Path("s.npy"), Path("t.npy"), T_gt)
    record = score_result(pair, source, target, wrong, 1.0)
    assert not record.success and record.fitness_gt == 1.0
    assert record.ambiguous is ambiguous
    assert (record.fitness == 1.0) if ambiguous else (record.fitness < 0.9)
    failed = score_result(pair, source, target, RegistrationResult.failed("no matches", "fpfh_ransac"), 0.5)
    assert not failed.ambiguous  # no estimate: nothing to call ambiguous
    table = summary_markdown([record, failed], "walls")
    assert f"| fpfh_ransac | 2 | {int(ambiguous)} |" in table
    assert record.to_json()["ambiguous"] is ambiguous


def test_overlap_under_several_transforms_measures_one_subset() -> None:
    """overlap_ratios scores every transform on the same source points; a bounded subset estimates the full ratio
    and a bound below one point is refused."""
    rng = np.random.default_rng(5)
    source = rng.uniform(-1, 1, size=(20000, 3))
    target = source[source[:, 0] > 0]  # the target sees half of the source
    shift = make_transform(np.eye(3), np.array([5.0, 0.0, 0.0]))
    full, gone = overlap_ratios(source, target, [np.eye(4), shift], 1e-6)
    assert full == pytest.approx(np.mean(source[:, 0] > 0)) and gone == 0.0
    assert overlap_ratio(source, target, np.eye(4), 1e-6, max_points=2000) == pytest.approx(full, abs=0.04)
    with pytest.raises(ValueError, match="max_points"):
        overlap_ratio(source, target, np.eye(4), 0.1, max_points=0)


def test_rotation_benchmark_turns_sources_with_their_ground_truth(tmp_path, capsys):
    """FPFH + RANSAC is rotation invariant: it registers the turned cases of the large-motion pair as it registers
    the pair as recorded; every case's ground truth maps its turned source onto the target; the PNG is written."""
    truth = _write_pairs(tmp_path)
    out = tmp_path / "results.json"
    assert main(["benchmark", str(tmp_path), "--preset", "indoor", "--method", "fpfh_ransac", "--rotations", "2",
                 "--rotation-seed", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 pairs, 6 cases with 2 rotations each" in printed and "| fpfh_ransac | 6 |" in printed
    assert "| method | as recorded | 0-30 deg | 30-60 deg | 60-90 deg | 90-120 deg | 120-180 deg |" in printed
    records = {r["id"]: r for r in json.loads(out.read_text())}
    assert sorted(records) == sorted(f"{name}{suffix}" for name in truth for suffix in ("", "@rot1", "@rot2"))
    assert all(records[f"large@rot{k}"]["success"] for k in (1, 2)) and records["large"]["success"]
    cases = {pair.id: pair for pair in rotated_cases(load_pairs(tmp_path), 2, seed=4)}
    source = np.load(tmp_path / "clouds" / "large_source.npy").astype(float)
    target_side = apply_transform(truth["large"], source)
    for k in (1, 2):
        case = cases[f"large@rot{k}"]
        record = records[case.id]
        assert case.case == record["case"] == k
        turned = apply_transform(case.source_motion, source)
        assert np.allclose(apply_transform(case.T_target_source, turned), target_side, atol=1e-6)
        assert record["gt_rotation_deg"] == pytest.approx(rotation_angle_deg(case.T_target_source))
    bins = rotation_bins([PairRecord(**{**_record_fields(r), "T_target_source": np.asarray(r["T_target_source"])})
                          for r in records.values()])["fpfh_ransac"]
    row = " | ".join(f"{b.successes}/{b.cases} ({100 * b.successes / b.cases:.1f})" if b.cases else "-" for b in bins)
    assert f"| {row} |" in printed
    png = tmp_path / "results_rotations.png"
    assert f"recall against rotation angle: {png}" in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _record_fields(record: dict) -> dict:
    """The PairRecord constructor arguments of a written record (its derived keys dropped)."""
    fields = {key: value for key, value in record.items() if key not in ("ambiguous", "sampled")}
    return {**fields, "warnings": []}


def test_uniform_rotations_follow_the_haar_angle_distribution():
    """Uniform on SO(3), the angle has density (1 - cos a) / pi: mean pi/2 + 2/pi (126.5 deg), and (pi/2 - 1)/pi
    (18.2 %) of the draws lie below 90 deg; a uniform angle about a uniform axis (mean 90 deg) would fail."""
    rng = np.random.default_rng(0)
    angles = np.array([rotation_angle_deg(uniform_rotation(rng)) for _ in range(4000)])
    assert angles.mean() == pytest.approx(np.degrees(np.pi / 2 + 2 / np.pi), abs=1.5)
    assert np.mean(angles < 90) == pytest.approx((np.pi / 2 - 1) / np.pi, abs=0.02)
    assert np.allclose(uniform_rotation(np.random.default_rng(7)), uniform_rotation(np.random.default_rng(7)))
    with pytest.raises(ValueError, match="--rotations"):
        rotated_cases([], -1)


def _lidar_pair_records(tmp_path: Path) -> list[PairRecord]:
    """Three LiDAR pairs turned by 10, 45 and 120 deg about z, the last flagged ambiguous in pairs.json; the method
    returns the ground truth on the first two and the identity on the third."""
    rng = np.random.default_rng(2)
    cloud = rng.uniform(-20, 20, size=(3000, 3))
    np.save(tmp_path / "cloud.npy", cloud.astype(np.float32))
    entries, estimates = [], {}
    for yaw, flagged in ((10, False), (45, False), (120, True)):
        T = make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(yaw)])), np.array([3.0, 0.0, 0.0]))
        entries.append({"id": f"yaw{yaw}", "category": "outdoor-real-test", "source": "cloud.npy",
                        "target": "cloud.npy", "T_target_source": T.tolist(), "geometrically_ambiguous": flagged,
                        "overlap": 0.5})
        estimates[f"yaw{yaw}"] = T if yaw < 100 else np.eye(4)
    (tmp_path / "pairs.json").write_text(json.dumps(entries))
    records = []
    for pair in load_pairs(tmp_path):
        result = RegistrationResult(T_target_source=estimates[pair.id], correspondences=Correspondences.empty(),
                                    inlier_mask=np.zeros(0, bool), inlier_rmse=0.0, timings={}, device="cpu",
                                    method="fpfh_ransac")
        records.append(score_result(pair, cloud, apply_transform(pair.T_target_source, cloud), result, 1.0))
    return records


def test_pairs_keep_their_extra_fields_and_flags(tmp_path):
    _lidar_pair_records(tmp_path)
    pairs = load_pairs(tmp_path)
    assert [pair.geometrically_ambiguous for pair in pairs] == [False, False, True]
    assert pairs[0].extras == {"geometrically_ambiguous": False, "overlap": 0.5}
    assert [pair.id for pair in select_category(pairs, "OUTDOOR")] == ["yaw10", "yaw45", "yaw120"]
    with pytest.raises(ValueError, match="categories: outdoor-real-test"):
        select_category(pairs, "indoor")


def test_summary_reports_recall_by_yaw_and_without_the_flagged_pairs(tmp_path):
    records = _lidar_pair_records(tmp_path)
    assert [round(r.gt_yaw_deg) for r in records] == [10, 45, 120]
    assert [r.success for r in records] == [True, True, False] and records[2].geometrically_ambiguous
    table = summary_markdown(records, "lidar")
    assert "| method | all | 0-30 deg | 30-90 deg | 90-180 deg |" in table
    assert "| fpfh_ransac | 2/3 (66.7) | 1/1 (100.0) | 1/1 (100.0) | 0/1 (0.0) |" in table
    assert "| method | all | without flagged | flagged only |" in table
    assert "| fpfh_ransac | 2/3 (66.7) | 2/2 (100.0) | 0/1 (0.0) |" in table
    assert "rotation" not in table.split("### Misses")[0]    # no rotation cases: no rotation section
    assert records[2].to_json()["geometrically_ambiguous"] is True


def test_indoor_pairs_get_no_lidar_breakdowns(tmp_path, capsys):
    _write_pairs(tmp_path)
    assert main(["benchmark", str(tmp_path), "--method", "fpfh_ransac", "--category", "indoor"]) == 0
    printed = capsys.readouterr().out
    assert "| fpfh_ransac | 2 |" in printed
    assert "### Recall by ground-truth yaw" not in printed and "### Pairs flagged" not in printed


def test_recall_by_bin_puts_each_edge_in_the_bin_above_it_and_180_in_the_last():
    bins = recall_by_bin([0.0, 29.9, 30.0, 90.0, 180.0], [True, False, True, True, False], ROTATION_BINS_DEG)
    assert [(b.low, b.high, b.cases, b.successes) for b in bins] == [
        (0.0, 30.0, 2, 1), (30.0, 60.0, 1, 1), (60.0, 90.0, 0, 0), (90.0, 120.0, 1, 1), (120.0, 180.0, 1, 0)]
    assert bins[0].recall == 0.5 and bins[2].recall is None
    with pytest.raises(ValueError, match="outside the bins"):
        recall_by_bin([181.0], [True], ROTATION_BINS_DEG)
    with pytest.raises(ValueError, match="increasing"):
        recall_by_bin([10.0], [True], (0.0, 90.0, 90.0))
    assert yaw_deg(make_transform(axis_angle_to_matrix(np.array([0.0, 0.0, -2.0])), np.zeros(3))) == pytest.approx(
        np.degrees(2.0))
