"""Pictures and recordings (scan.runtime.viz, scan-render, scan-infer --render) on hand-built scenes.

Every colour check reads the written PNG back and looks at the pixel that the picture convention
(x forward = up, y left = left, the sensor in the middle) puts a point of known x, y in.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scan.runtime.io import pack_label, write_bin, write_label
from scan.runtime.labels import KITTI_RAW_NAMES
from scan.runtime.viz.palette import ERROR_RGB, KITTI_COLOR_MAP_BGR, KITTI_RGB, instance_colours
from scan.runtime.viz.raster import BevGrid, halo, rasterise

PIL = pytest.importorskip("PIL", reason="the viz extra (Pillow) is not installed: pip install 'scan-lps[viz]'")
from PIL import Image  # noqa: E402

from scan.runtime.viz.render import BACKGROUND, INK, View, legend_groups, render, save_png  # noqa: E402

CAR, ROAD, VEG, POLE, BICYCLE = KITTI_RGB[10], KITTI_RGB[40], KITTI_RGB[70], KITTI_RGB[80], KITTI_RGB[11]
GRID = BevGrid(extent=20.0, pixel=0.5)  # 80 x 80 pixels; cell centres at 0.25 + k * 0.5 m


def cell(x: float, y: float, grid: BevGrid = GRID) -> tuple[int, int]:
    """(row, col) of the point, worked out by hand from the convention (not through BevGrid)."""
    return int((grid.extent - x) // grid.pixel), int((grid.extent - y) // grid.pixel)


def png_pixels(fig, tmp_path: Path) -> np.ndarray:
    """The figure written as PNG and read back: uint8 [H, W, 3]."""
    path = save_png(fig.image, tmp_path / "fig.png")
    return np.asarray(Image.open(path).convert("RGB"))


def at(img: np.ndarray, fig, panel: int, x: float, y: float) -> tuple[int, ...]:
    """The colour the picture shows at (x, y) metres in a panel, checked against the hand-worked cell."""
    u, v = fig.pixel(panel, x, y)
    row, col = cell(x, y)
    left, top = fig.panels[panel]
    assert (v - top, u - left) == (row, col)
    return tuple(int(c) for c in img[v, u])


def view(semantic, instance=None, title="labels", centroids=None) -> View:
    semantic = np.asarray(semantic, dtype=np.int64)
    inst = np.zeros_like(semantic) if instance is None else np.asarray(instance, dtype=np.int64)
    return View(title=title, semantic=semantic, instance=inst, centroids=centroids)


# -------------------------------------------------------------------------------------------------
# palette and rasteriser (numpy only)
# -------------------------------------------------------------------------------------------------


def test_palette_is_the_yaml_bgr_table_in_rgb():
    assert set(KITTI_RGB) == set(KITTI_RAW_NAMES)
    for k, (b, g, r) in KITTI_COLOR_MAP_BGR.items():
        assert KITTI_RGB[k] == (r, g, b)
    # The colours users know: blue cars, magenta road, green vegetation, yellow-orange buildings.
    assert CAR == (100, 150, 245) and ROAD == (255, 0, 255) and VEG == (0, 175, 0)
    assert KITTI_RGB[50] == (255, 200, 0) and KITTI_RGB[252] == CAR


def test_grid_pixels_follow_the_convention():
    grid = BevGrid(extent=10.0, pixel=0.5)
    xy = np.array([[4.25, 2.25], [-9.75, -9.75], [9.75, 9.75], [10.5, 0.0], [0.0, -10.5], [np.nan, 0.0]])
    row, col, inside = grid.pixels(xy)
    assert inside.tolist() == [True, True, True, False, False, False]
    assert (row[0], col[0]) == (11, 15) == cell(4.25, 2.25, grid)
    assert (row[1], col[1]) == (39, 39) and (row[2], col[2]) == (0, 0)


def test_rasterise_class_priority_then_height():
    # Cell A: a car point under a road point above it; cell B: two road points at different heights.
    xyz = np.array([[8.75, 4.75, 0.0], [8.75, 4.75, 1.0], [-6.25, 2.75, 0.0], [-6.25, 2.75, 0.8]])
    prio = np.array([4, 1, 1, 1])
    win = rasterise(xyz, prio, GRID)
    assert win[cell(8.75, 4.75)] == 0
    assert win[cell(-6.25, 2.75)] == 3
    assert (win >= 0).sum() == 2
    big = rasterise(xyz[:1], prio[:1], GRID, point_size=3)
    r, c = cell(8.75, 4.75)
    assert (big >= 0).sum() == 9 and np.all(big[r - 1:r + 2, c - 1:c + 2] == 0)


@pytest.mark.parametrize("point_size", [1, 2, 3])
def test_rasterise_matches_a_brute_force_loop(point_size):
    rng = np.random.default_rng(7)
    grid = BevGrid(extent=4.0, pixel=0.5)  # 16 x 16
    xyz = np.concatenate([rng.uniform(-4.5, 4.5, (300, 2)), rng.uniform(-2, 1, (300, 1))], axis=1)
    prio = rng.integers(0, 4, 300)
    want = np.full((16, 16), -1)
    lo = -(point_size // 2)
    for i, (x, y, z) in enumerate(xyz):
        r0, c0 = int(np.floor((4.0 - x) / 0.5)), int(np.floor((4.0 - y) / 0.5))
        if not (0 <= r0 < 16 and 0 <= c0 < 16):
            continue
        for r in range(r0 + lo, r0 + lo + point_size):
            for c in range(c0 + lo, c0 + lo + point_size):
                if 0 <= r < 16 and 0 <= c < 16:
                    j = want[r, c]
                    if j < 0 or (prio[i], z) > (prio[j], xyz[j, 2]):
                        want[r, c] = i
    np.testing.assert_array_equal(rasterise(xyz, prio, grid, point_size), want)


def test_halo_rings_each_instance_in_place():
    owner = np.zeros((7, 7), dtype=np.int64)
    owner[3, 3] = 5
    ring = halo(owner, 1)
    assert ring[3, 3] == 0 and (ring == 5).sum() == 8 and np.all(ring[2:5, 2:5][owner[2:5, 2:5] == 0] == 5)


# -------------------------------------------------------------------------------------------------
# render: colours at known cells, legend, instances, error view
# -------------------------------------------------------------------------------------------------


def test_classes_at_known_cells(tmp_path):
    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, -1.5], [13.75, -14.25, 0.5]])
    fig = render(xyz, [view([10, 40, 70])], grid=GRID, point_size=1)
    img = png_pixels(fig, tmp_path)
    assert at(img, fig, 0, 8.75, 4.75) == CAR
    assert at(img, fig, 0, -6.25, 2.75) == ROAD
    assert at(img, fig, 0, 13.75, -14.25) == VEG
    assert at(img, fig, 0, 16.25, -16.25) == BACKGROUND


def test_small_things_stay_visible_under_canopy(tmp_path):
    # A pole point and a car point each under taller vegetation in their cells: both stay visible.
    xyz = np.array([[4.75, 4.75, 0.0], [4.75, 4.75, 1.4], [-6.25, 4.75, -1.0], [-6.25, 4.75, 1.4]])
    fig = render(xyz, [view([80, 70, 10, 70])], grid=GRID, point_size=1)
    img = png_pixels(fig, tmp_path)
    assert at(img, fig, 0, 4.75, 4.75) == POLE
    assert at(img, fig, 0, -6.25, 4.75) == CAR


def _legend(img: np.ndarray, fig) -> np.ndarray:
    right = fig.panels[-1][0] + fig.grid.size
    return img[:, right + 1:]


def _has(region: np.ndarray, rgb: tuple[int, int, int]) -> int:
    return int(np.all(region == np.array(rgb, dtype=np.uint8), axis=-1).sum())


def test_legend_names_the_classes_shown(tmp_path):
    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, 0.0]])
    fig = render(xyz, [view([10, 40])], grid=GRID, point_size=1)
    legend = _legend(png_pixels(fig, tmp_path), fig)
    swatch = 14
    assert _has(legend, CAR) >= (swatch - 1) ** 2 and _has(legend, ROAD) >= (swatch - 1) ** 2
    assert _has(legend, BICYCLE) == 0 and _has(legend, VEG) == 0
    assert fig.image.width > fig.panels[-1][0] + fig.grid.size + 100  # room for the names
    # the legend names its ids: label ids, as the .label files and the objects' label_id hold them
    heading, entries = legend_groups("semantickitti", {10, 40}, False)[0]
    assert heading == "classes (label_id)" and [t for t, _ in entries] == ["10 car", "40 road"]
    heading, entries = legend_groups("nuscenes", {4}, True)[0]
    assert heading == "classes (label_id)" and [t for t, _ in entries] == ["4 car"]


def test_moving_classes_and_lane_marking_draw_as_their_evaluated_class(tmp_path):
    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, 0.0]])
    fig = render(xyz, [view([252, 60])], grid=GRID, point_size=1)  # moving-car, lane-marking
    img = png_pixels(fig, tmp_path)
    assert at(img, fig, 0, 8.75, 4.75) == CAR and at(img, fig, 0, -6.25, 2.75) == ROAD


def test_instances_get_a_ring_in_their_colour_and_centroids_a_dot(tmp_path):
    # One car instance: ten points in a line x = 8.75 .. 13.25 m at y = 4.75 m; one road point.
    xs = 8.75 + 0.5 * np.arange(10)
    xyz = np.concatenate([np.stack([xs, np.full(10, 4.75), np.zeros(10)], axis=1), [[-12.25, -12.25, 0.0]]])
    gt = view([10] * 10 + [40], [5] * 10 + [0])
    pred = view([10] * 10 + [40], [1] * 10 + [0], title="prediction", centroids=np.array([[-4.25, 12.75]]))
    fig = render(xyz, [gt, pred], grid=GRID, point_size=1)
    img = png_pixels(fig, tmp_path)
    ring5 = tuple(int(c) for c in instance_colours(np.array([5]))[0])
    ring1 = tuple(int(c) for c in instance_colours(np.array([1]))[0])
    assert ring5 != ring1
    # The empty cell below the instance's last point carries the instance's ring.
    assert at(img, fig, 0, 8.25, 4.75) == ring5 and at(img, fig, 1, 8.25, 4.75) == ring1
    assert at(img, fig, 0, 8.75, 4.75) == CAR
    # Ground truth: the centroid is the instance's mean point (11.0, 4.75); prediction: the model's.
    u, v = fig.pixel(0, 11.0, 4.75)
    assert tuple(img[v, u]) == INK
    assert at(img, fig, 1, 11.0, 4.75) == CAR
    assert at(img, fig, 1, -4.25, 12.75) == INK
    assert at(img, fig, 1, -12.25, -12.25) == ROAD  # stuff: no ring


def test_error_view_colours(tmp_path):
    cells = [(8.75, 4.75), (-6.25, 2.75), (13.75, -14.25), (-12.25, -12.25)]
    xyz = np.array([[x, y, 0.0] for x, y in cells])
    gt = view([10, 10, 0, 252], title="ground truth")       # car, car, unlabeled, moving-car
    pred = view([10, 40, 10, 10], title="prediction")       # car, road, car, car
    fig = render(xyz, [gt, pred], grid=GRID, point_size=1)
    img = png_pixels(fig, tmp_path)
    assert len(fig.panels) == 3 and fig.titles[2].startswith("error view: 66.7 % of 3 labelled")
    got = [at(img, fig, 2, x, y) for x, y in cells]
    assert got == [ERROR_RGB["correct"], ERROR_RGB["wrong"], ERROR_RGB["unlabelled"], ERROR_RGB["correct"]]
    legend = _legend(img, fig)
    assert all(_has(legend, ERROR_RGB[k]) >= 100 for k in ("correct", "wrong", "unlabelled"))
    # Side by side: the ground truth left, the prediction in the middle.
    assert at(img, fig, 0, -6.25, 2.75) == CAR and at(img, fig, 1, -6.25, 2.75) == ROAD


def test_nuscenes_ids_take_the_nuscenes_palette(tmp_path):
    from scan.runtime.viz.palette import NUSCENES_RGB

    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, 0.0]])
    fig = render(xyz, [view([4, 11])], grid=GRID, point_size=1, dataset="nuscenes")  # car, driveable
    img = png_pixels(fig, tmp_path)
    assert at(img, fig, 0, 8.75, 4.75) == NUSCENES_RGB[4] == (255, 158, 0)
    assert at(img, fig, 0, -6.25, 2.75) == NUSCENES_RGB[11]
    assert _has(_legend(img, fig), (255, 158, 0)) >= 100


def test_non_finite_points_neither_draw_nor_move_a_centroid(tmp_path):
    xyz = np.array([[8.75, 4.75, 0.0], [np.nan, 4.75, 0.0], [np.inf, np.inf, 0.0]])
    fig = render(xyz, [view([10, 10, 10], [2, 2, 2])], grid=GRID, point_size=1)
    img = png_pixels(fig, tmp_path)
    assert at(img, fig, 0, 8.75, 4.75) == INK  # the centroid: the one finite point


def test_render_rejects_labels_of_another_scan():
    with pytest.raises(ValueError, match="3 semantic and 3 instance labels for 2 points"):
        render(np.zeros((2, 3)), [view([10, 10, 10])], grid=GRID)


# -------------------------------------------------------------------------------------------------
# the commands
# -------------------------------------------------------------------------------------------------


def kitti_scene(root: Path, seq: str = "08") -> tuple[Path, np.ndarray, np.ndarray]:
    """A four-point scan in the SemanticKITTI layout with ground truth; returns (scan, xyz, truth words)."""
    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, 0.0], [13.75, -14.25, 0.0], [-12.25, -12.25, 0.0]], np.float32)
    points = np.concatenate([xyz, np.full((4, 1), 0.3, np.float32)], axis=1)
    scan = write_bin(root / "sequences" / seq / "velodyne" / "000000.bin", points)
    truth = pack_label(np.array([10, 10, 0, 40]), np.array([1, 1, 0, 0]))
    write_label(root / "sequences" / seq / "labels" / "000000.label", truth)
    return scan, xyz, truth


def test_scan_render_side_by_side_with_ground_truth_found_beside_the_scan(tmp_path):
    from scan.runtime.viz.cli import main

    scan, xyz, _ = kitti_scene(tmp_path / "data")
    pred = write_label(tmp_path / "pred.label", pack_label(np.array([10, 40, 40, 40]), np.array([1, 0, 0, 0])))
    out = tmp_path / "pic" / "scan.png"
    out.parent.mkdir()
    r = CliRunner().invoke(main, [str(scan), "--pred", str(pred), "-o", str(out), "--extent", "20", "--pixel",
                                  "0.5", "--point-size", "1"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert f"wrote {out}" in r.output
    img = np.asarray(Image.open(out).convert("RGB"))
    fig = render(xyz, [view([10, 10, 0, 40]), view([10, 40, 40, 40])], grid=GRID, point_size=1)
    assert img.shape[:2] == (fig.image.height, fig.image.width)
    assert at(img, fig, 0, -6.25, 2.75) == CAR and at(img, fig, 1, -6.25, 2.75) == ROAD
    assert at(img, fig, 2, -6.25, 2.75) == ERROR_RGB["wrong"]
    assert at(img, fig, 2, -12.25, -12.25) == ERROR_RGB["correct"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["scan.png"]  # no temporary file left


def test_scan_render_runs_the_model_and_marks_its_centroids(tmp_path, exported_small, tiny_scans, predictor):
    from scan.runtime.viz.cli import main
    from scan.runtime.viz.scene import result_view

    scan = write_bin(tmp_path / "000001.bin", tiny_scans[0])
    out = tmp_path / "model.png"
    r = CliRunner().invoke(main, [str(scan), "-m", str(exported_small.onnx_path), "-o", str(out), "--threads", "2"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    result = predictor(tiny_scans[0])
    want = render(tiny_scans[0][:, :3], [result_view(result, f"prediction ({exported_small.onnx_path.name})")],
                  footer=str(scan))
    assert len(want.panels) == 1
    np.testing.assert_array_equal(np.asarray(Image.open(out).convert("RGB")), np.asarray(want.image))


def test_scan_render_reads_every_format_by_name_or_format(tmp_path, write_every_format):
    """scan-render reads through the reader table: a nuScenes x__LIDAR_TOP__1.pcd.bin by its name,
    every other format too, a file whose name says nothing with --format, and a .pcd forced as raw
    float32 is refused by its header. Every picture shows the same map."""
    from scan.runtime.viz.cli import main

    xyz = np.array([[8.75, 4.75, 0.0], [-6.25, 2.75, 0.0], [13.75, -14.25, 0.0], [-12.25, -12.25, 0.0]], np.float32)
    files = write_every_format(np.c_[xyz, np.full(4, 0.3, np.float32)], tmp_path / "scans", stem="x__LIDAR_TOP__1")
    pred = write_label(tmp_path / "pred.label", pack_label(np.array([10, 40, 40, 40]), np.zeros(4, int)))
    fig = render(xyz, [view([10, 40, 40, 40])], grid=GRID, point_size=1)
    (left, top), s = fig.panels[0], GRID.size
    args = ["--pred", str(pred), "--extent", "20", "--pixel", "0.5", "--point-size", "1"]

    def draw(scan: Path, *extra: str) -> np.ndarray:
        out = tmp_path / f"{scan.name}.png"
        r = CliRunner().invoke(main, [str(scan), *args, "-o", str(out), *extra], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        img = np.asarray(Image.open(out).convert("RGB"))
        assert at(img, fig, 0, 8.75, 4.75) == CAR and at(img, fig, 0, -6.25, 2.75) == ROAD
        return img[top:top + s, left:left + s]

    maps = {name: draw(path) for name, path in files.items()}
    for name, m in maps.items():
        np.testing.assert_array_equal(m, maps["kitti"], err_msg=name)
    odd = tmp_path / "scan.dat"
    odd.write_bytes(files["nuscenes"].read_bytes())
    np.testing.assert_array_equal(draw(odd, "--format", "nuscenes"), maps["kitti"])
    r = CliRunner().invoke(main, [str(odd), *args, "-o", str(tmp_path / "o.png")])
    assert r.exit_code == 1 and "unknown scan format" in r.output
    r = CliRunner().invoke(main, [str(files["pcd"]), *args, "-o", str(tmp_path / "o.png"), "--format", "kitti"])
    assert r.exit_code == 1 and "starts with a PCD header" in r.output and not (tmp_path / "o.png").exists()


def test_scan_render_needs_something_to_write(tmp_path):
    from scan.runtime.viz.cli import main

    scan, _, _ = kitti_scene(tmp_path)
    r = CliRunner().invoke(main, [str(scan)])
    assert r.exit_code == 2 and "give -o/--output PNG and/or --rrd FILE" in r.output


def test_bad_label_file_is_named(tmp_path):
    from scan.runtime.viz.cli import main

    scan, _, _ = kitti_scene(tmp_path)
    bad = write_label(tmp_path / "bad.label", np.zeros(3, np.uint32))
    r = CliRunner().invoke(main, [str(scan), "--labels", str(bad), "--pred", str(bad), "-o", str(tmp_path / "x.png")])
    assert r.exit_code == 1 and str(bad) in r.output and "3" in r.output and "4" in r.output
    assert not (tmp_path / "x.png").exists()


def test_missing_pillow_names_the_extra(tmp_path, monkeypatch, exported_small):
    from scan.runtime.cli import main as infer_main
    from scan.runtime.viz.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "PIL" else real(name, *a))
    scan, _, _ = kitti_scene(tmp_path)
    for cmd, args in ((main, [str(scan), "-o", str(tmp_path / "x.png")]),
                      (infer_main, [str(scan), "-m", str(exported_small.onnx_path), "-o", str(tmp_path / "o"),
                                    "--render", str(tmp_path / "r")])):
        r = CliRunner().invoke(cmd, args)
        assert r.exit_code == 1 and "pip install 'scan-lps[viz]'" in r.output, r.output
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "o").exists()


def test_runtime_imports_without_pillow_or_rerun():
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('PIL', 'rerun'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import numpy as np\n"
        "import scan.runtime, scan.runtime.cli, scan.runtime.viz.cli, scan.runtime.viz.scene\n"
        "from scan.runtime.viz import MissingExtraError\n"
        "from scan.runtime.viz.render import View, render\n"
        "try:\n"
        "    render(np.zeros((1, 3)), [View('v', np.zeros(1, int), np.zeros(1, int))])\n"
        "except MissingExtraError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "pip install 'scan-lps[viz]'" in out


def test_scan_infer_render_writes_one_picture_per_scan(tmp_path, exported_small):
    from scan.runtime.cli import main as infer_main

    root = tmp_path / "data"
    kitti_scene(root, "08")
    r = CliRunner().invoke(infer_main, [str(root), "--split", "valid", "-m", str(exported_small.onnx_path), "-o",
                                        str(tmp_path / "pred"), "--render", str(tmp_path / "viz"), "-q"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    pngs = sorted(str(p.relative_to(tmp_path / "viz")) for p in (tmp_path / "viz").rglob("*") if p.is_file())
    assert pngs == ["sequences/08/predictions/000000.png"]
    img = Image.open(tmp_path / "viz" / pngs[0])
    grid = BevGrid()
    assert img.width > 3 * grid.size  # ground truth, prediction and the error view


# -------------------------------------------------------------------------------------------------
# the rerun recording
# -------------------------------------------------------------------------------------------------


def _chunks(path: Path) -> dict[str, dict[str, list]]:
    """Entity path → component → values, read back with rerun's own reader."""
    rc = pytest.importorskip("rerun.chunk")
    out: dict[str, dict[str, list]] = {}
    for ch in rc.RrdReader(path).store().stream():
        batch = ch.to_record_batch()
        comp = out.setdefault(ch.entity_path, {})
        for name in batch.schema.names:
            if not name.startswith(("rerun.", "log_")):
                comp[name] = batch.column(name).to_pylist()[0]
    return out


def test_recording_reads_back(tmp_path):
    pytest.importorskip("rerun", reason="the rerun extra is not installed: pip install 'scan-lps[rerun]'")
    from scan.runtime.viz.cli import main

    scan, xyz, _ = kitti_scene(tmp_path / "data")
    pred = write_label(tmp_path / "pred.label", pack_label(np.array([252, 40, 40, 40]), np.array([3, 0, 0, 0])))
    rrd = tmp_path / "out" / "scan.rrd"
    rrd.parent.mkdir()
    r = CliRunner().invoke(main, [str(scan), "--pred", str(pred), "--rrd", str(rrd)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["scan.rrd"]
    got = _chunks(rrd)
    assert {"/ground_truth/points", "/ground_truth/centroids", "/ground_truth/instances", "/prediction/points",
            "/prediction/centroids", "/prediction/instances"} <= set(got)
    gt, pr = got["/ground_truth/points"], got["/prediction/points"]
    np.testing.assert_allclose(np.array(gt["Points3D:positions"]), xyz)
    assert gt["Points3D:class_ids"] == [10, 10, 0, 40] and gt["instance_id"] == [1, 1, 0, 0]
    assert pr["Points3D:class_ids"] == [10, 40, 40, 40] and pr["instance_id"] == [3, 0, 0, 0]
    cen = got["/ground_truth/centroids"]
    np.testing.assert_allclose(np.array(cen["Points3D:positions"]), [xyz[:2].mean(axis=0)], atol=1e-6)
    assert cen["Points3D:labels"] == ["car #1"] and cen["instance_id"] == [1]
    assert len(got["/prediction/instances"]["Points3D:positions"]) == 1
    context = str(got["/"].get("AnnotationContext:context"))
    for name in ("car", "road", "traffic-sign", "unlabeled"):
        assert f"'{name}'" in context
