"""Recorded drives: scan-infer on MCAP, rosbag2 (sqlite3, folder) and ROS 1 bags; labelled bags out.

Input bags are written two ways: by ``scan.synth_bag`` (through rosbags) and by the ``mcap``
library with ``mcap-ros2-support`` and a hand-written message definition (independent of rosbags
and of this project). Every output bag is read back with rosbags and, where it is MCAP, with the
mcap library. The oracle for the labels is scan-infer (or the Predictor) on the same scans as
``.bin`` files, the points built here from the driver layout's definition.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="mcap is not installed (the dev extra)")
mcap_ros2_writer = pytest.importorskip("mcap_ros2.writer", reason="mcap-ros2-support is not installed")
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402

from scan.runtime.cli import main  # noqa: E402
from scan.runtime.io import read_label, write_bin  # noqa: E402
from scan.synth_bag import STAMP_LAG_NS, START_NS, write_drive  # noqa: E402
from helpers import LAYOUTS, expected, pack, sample_rows  # noqa: E402

SCALE = str(1 / 255)
PERIOD_NS = 100_000_000

# sensor_msgs/PointCloud2 as a ROS 2 concatenated message definition (what ros2 bag record stores).
POINTCLOUD2_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def layout_points(scan: np.ndarray, driver: str) -> np.ndarray:
    """What a driver layout carries for a synthetic scan: x, y, z and reflectance x 255 (uint8 for autoware)."""
    out = scan.astype(np.float32).copy()
    inten = scan[:, 3] * np.float32(255)
    out[:, 3] = np.clip(np.round(inten), 0, 255) if driver == "autoware" else inten
    return out


def stems(n: int) -> list[str]:
    return [f"{i:06d}_{START_NS + i * PERIOD_NS - STAMP_LAG_NS}" for i in range(n)]


@pytest.fixture(scope="module")
def drive_scans(tiny_scans):
    return [np.ascontiguousarray(s[::2]) for s in tiny_scans]  # ~2.8k points each


def mcap_drive(path: Path, messages: list[tuple[str, dict]], *, extra: tuple = ()) -> Path:
    """An MCAP file written by mcap-ros2-support: (topic, PointCloud2 dict) at 10 Hz, plus ``extra``
    (topic, datatype, msgdef, dict) messages."""
    with open(path, "wb") as f:
        w = mcap_ros2_writer.Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        for i, (topic, msg) in enumerate(messages):
            t = START_NS + i * PERIOD_NS
            w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=i)
        for topic, datatype, msgdef, msg in extra:
            s = w.register_msgdef(datatype, msgdef)
            w.write_message(topic, s, msg, log_time=START_NS, publish_time=START_NS)
        w.finish()
    return path


def cloud_dict(fields, step: int, data: bytes, width: int, frame_id: str = "lidar", stamp: int = START_NS) -> dict:
    return {"header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": frame_id},
            "height": 1, "width": width,
            "fields": [{"name": f.name, "offset": f.offset, "datatype": f.datatype, "count": 1} for f in fields],
            "is_bigendian": False, "point_step": step, "row_step": step * width, "data": data, "is_dense": True}


# ----- drives in ----------------------------------------------------------------------------------


@pytest.mark.parametrize("container,driver", [("drive.mcap", "velodyne"), ("drive_sqlite3", "ouster"),
                                              ("drive.bag", "autoware")])
def test_every_container_gives_the_labels_of_the_same_scans_as_bin(tmp_path, exported_small, drive_scans,
                                                                   container, driver):
    bag = tmp_path / container
    assert write_drive(bag, drive_scans, driver=driver, storage="sqlite3") == 3
    bins = tmp_path / "bins"
    for stem, scan in zip(stems(3), drive_scans):
        write_bin(bins / f"{stem}.bin", layout_points(scan, driver))
    r_bin = run(bins, "-m", exported_small.onnx_path, "-o", tmp_path / "from_bin", "--intensity-scale", SCALE, "-q")
    r_bag = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "from_bag", "--intensity-scale", SCALE, "-q")
    assert r_bin.exit_code == 0 and r_bag.exit_code == 0, r_bag.output
    assert "3 frames → " in r_bag.stdout
    for stem, scan in zip(stems(3), drive_scans):
        want = read_label(tmp_path / "from_bin" / f"{stem}.label", num_points=len(scan))
        np.testing.assert_array_equal(read_label(tmp_path / "from_bag" / f"{stem}.label", num_points=len(scan)), want)


@pytest.mark.parametrize("driver", list(LAYOUTS))
def test_mcap_written_by_the_mcap_library_in_each_driver_layout(tmp_path, predictor, exported_small, driver):
    fields, step, imax = LAYOUTS[driver]
    rows = [sample_rows(300, seed=k, intensity_max=imax) for k in range(2)]
    for frame in rows:  # keep them in the model's range, where they get real labels
        for r in frame:
            r["z"] = r["z"] / 20 - 1.0
    msgs = [("/lidar/points", cloud_dict(fields, step, pack(fields, step, f), len(f),
                                         stamp=START_NS + i * PERIOD_NS)) for i, f in enumerate(rows)]
    bag = mcap_drive(tmp_path / "drive.mcap", msgs)
    out = tmp_path / "out"
    r = run(bag, "-m", exported_small.onnx_path, "-o", out, "--intensity-scale", 1 / imax, "-q")
    assert r.exit_code == 0, r.output
    from scan.runtime.predictor import Predictor

    ref = Predictor(exported_small.onnx_path, threads=2, intensity_scale=1 / imax)
    for i, frame in enumerate(rows):
        got = read_label(out / f"{i:06d}_{START_NS + i * PERIOD_NS}.label", num_points=300)
        np.testing.assert_array_equal(got, ref(expected(frame)).labels)


def test_window_every_and_max_frames_select_by_bag_time(tmp_path, exported_small, drive_scans):
    bag = tmp_path / "d.mcap"
    write_drive(bag, [drive_scans[i % 3] for i in range(6)])

    def names(*opts):
        out = tmp_path / ("o" + "_".join(map(str, opts)))
        r = run(bag, "-m", exported_small.onnx_path, "-o", out, "-q", *opts)
        assert r.exit_code == 0, r.output
        return sorted(p.name.split("_")[0] for p in out.iterdir())
    # messages at 0.0 .. 0.5 s; the window [0.15, 0.45) holds 0.2, 0.3, 0.4 (indexes count from the window)
    assert names("--start", 0.15, "--end", 0.45) == ["000000", "000001", "000002"]
    assert names("--every", 2) == ["000000", "000002", "000004"]
    assert names("--every", 2, "--max-frames", 2) == ["000000", "000002"]
    assert names("--start", 0.35, "--output-format", "npz") == ["000000", "000001"]


# ----- labelled bags out --------------------------------------------------------------------------


def _fields_dtype(msg) -> np.dtype:
    """numpy dtype from a decoded message's own field table (not this project's)."""
    codes = {2: "u1", 4: "<u2", 6: "<u4", 7: "<f4"}
    return np.dtype({"names": [f.name for f in msg.fields], "formats": [codes[f.datatype] for f in msg.fields],
                     "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})


def _check_frame(cloud, markers, label: np.ndarray, scan: np.ndarray, stamp: int, objects: list[dict]) -> None:
    assert cloud.header.frame_id == "lidar" and markers.markers[0].header.frame_id == "lidar"
    assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == stamp
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "label", "instance", "confidence"]
    assert [f.datatype for f in cloud.fields] == [7, 7, 7, 7, 4, 6, 7]
    pts = np.frombuffer(bytes(cloud.data), _fields_dtype(cloud))
    assert cloud.width * cloud.height == len(scan) == len(pts)
    np.testing.assert_array_equal(np.stack([pts["x"], pts["y"], pts["z"]], 1), scan[:, :3])
    np.testing.assert_array_equal(pts["label"], label & 0xFFFF)
    np.testing.assert_array_equal(pts["instance"], label >> 16)
    # unlabelled points (outside the range, none in range within 1 m) have confidence 0; points
    # outside the range keep confidence 0 with their neighbour's class; the rest a softmax probability
    assert (pts["confidence"][(label & 0xFFFF) == 0] == 0).all()
    assert (pts["confidence"] > 0).mean() > 0.5
    assert (pts["confidence"] <= 1).all()
    m = markers.markers
    assert m[0].action == 3 and len(m) == 1 + 2 * len(objects)
    for box, text, o in zip(m[1::2], m[2::2], objects):
        assert (box.type, box.ns, box.id, text.type, text.ns, text.id) == (1, "boxes", o["id"], 9, "labels", o["id"])
        assert text.text == f"{o['class_name']} {o['id']}"
        np.testing.assert_allclose([box.pose.position.x, box.pose.position.y, box.pose.position.z], o["center"],
                                   atol=1e-5)
        yaw = 2 * np.arctan2(box.pose.orientation.z, box.pose.orientation.w)
        assert np.isclose(np.cos(yaw - o["yaw"]), 1, atol=1e-9)
        assert box.scale.x == pytest.approx(max(o["length"], 0.05), abs=1e-5)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, exported_small, drive_scans):
    """A velodyne MCAP drive and its per-frame labels and objects from scan-infer."""
    root = tmp_path_factory.mktemp("labelled")
    bag = root / "drive.mcap"
    write_drive(bag, drive_scans)
    r = run(bag, "-m", exported_small.onnx_path, "-o", root / "frames", "--objects", "-q")
    assert r.exit_code == 0, r.output
    labels = [read_label(root / "frames" / f"{s}.label") for s in stems(3)]
    objects = [json.loads((root / "frames" / f"{s}.json").read_text()) for s in stems(3)]
    return bag, labels, objects


@pytest.mark.parametrize("target,storage", [("result.mcap", None), ("result_sqlite3", "sqlite3"),
                                            ("result_mcap", "mcap")])
def test_labelled_bag_reads_back_with_rosbags_and_mcap(tmp_path, exported_small, drive_scans, labelled, target,
                                                       storage):
    bag, labels, objects = labelled
    out = tmp_path / target
    opts = [] if storage is None else ["--output-format", "rosbag2", "--bag-storage", storage]
    r = run(bag, "-m", exported_small.onnx_path, "-o", out, *opts)
    assert r.exit_code == 0, r.output
    assert re.search(r"3 frames → .*result", r.stdout)
    assert [p.name for p in tmp_path.iterdir()] == [target]  # no temporary left
    stamps = [START_NS + i * PERIOD_NS - STAMP_LAG_NS for i in range(3)]
    with AnyReader([out]) as reader:
        topics = {t: (i.msgtype, i.msgcount) for t, i in reader.topics.items()}
        assert topics == {"/points/panoptic": ("sensor_msgs/msg/PointCloud2", 3),
                          "/points/objects": ("visualization_msgs/msg/MarkerArray", 3)}
        got: dict[str, list] = {"/points/panoptic": [], "/points/objects": []}
        for conn, t, raw in reader.messages():
            got[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
    assert [t for t, _ in got["/points/panoptic"]] == [START_NS + i * PERIOD_NS for i in range(3)]
    for i in range(3):
        _check_frame(got["/points/panoptic"][i][1], got["/points/objects"][i][1], labels[i], drive_scans[i],
                     stamps[i], objects[i])
    mcap_file = out if storage is None else (out / f"{out.name}.mcap" if storage == "mcap" else None)
    if mcap_file is None:
        return
    with open(mcap_file, "rb") as f:
        decoded: dict[str, list] = {"/points/panoptic": [], "/points/objects": []}
        for _schema, channel, message, msg in mcap_reader.make_reader(
                f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            decoded[channel.topic].append(msg)
            assert message.log_time == START_NS + (len(decoded[channel.topic]) - 1) * PERIOD_NS
    for i in range(3):
        _check_frame(decoded["/points/panoptic"][i], decoded["/points/objects"][i], labels[i], drive_scans[i],
                     stamps[i], objects[i])


def test_an_existing_folder_is_not_overwritten_and_an_mcap_file_is_replaced_whole(tmp_path, exported_small, labelled):
    bag = labelled[0]
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("keep")
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "taken", "--output-format", "rosbag2")
    assert r.exit_code != 0 and "exists" in r.output and "nothing was segmented" in r.output
    assert (tmp_path / "taken" / "x").read_text() == "keep"
    res = tmp_path / "result.mcap"
    res.write_bytes(b"an older file")
    assert run(bag, "-m", exported_small.onnx_path, "-o", res, "--max-frames", 2, "-q").exit_code == 0
    with AnyReader([res]) as reader:
        assert reader.topics["/points/panoptic"].msgcount == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.mcap", "taken"]


def test_an_interrupted_bag_leaves_nothing_and_its_leftovers_are_removed(tmp_path, drive_scans):
    from scan.runtime.bag_writer import BagWriter, remove_stale_bag_temps

    for name in ("x.mcap", "x.bag", "x_folder"):
        with pytest.raises(KeyboardInterrupt):
            with BagWriter(tmp_path / name) as bag:
                bag.add_connection("/points", "sensor_msgs/msg/PointCloud2")
                raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    left = tmp_path / ".x.mcap.0123abcd.tmp"
    (left / "x").mkdir(parents=True)
    other = tmp_path / ".y.mcap.0123abcd.tmp"
    other.mkdir()
    assert remove_stale_bag_temps(tmp_path / "x.mcap") == [left]
    assert sorted(p.name for p in tmp_path.iterdir()) == [other.name]


# ----- the live replay ----------------------------------------------------------------------------


def test_realtime_replay_prints_totals_that_add_up(tmp_path, exported_small, drive_scans):
    bag = tmp_path / "d.mcap"
    write_drive(bag, [drive_scans[i % 3] for i in range(12)], rate_hz=20)
    r = run(bag, "-m", exported_small.onnx_path, "--realtime", "-o", tmp_path / "kept.mcap", "--threads", 1)
    assert r.exit_code == 0, r.output
    lines = r.stdout.strip().splitlines()
    assert lines[-2].split()[:4] == ["frames", "in", "done", "dropped"]
    frames_in, done, dropped, stale, failed = map(int, lines[-1].split()[:5])
    assert frames_in == 12 and done + dropped == 12 and failed == stale == 0 and done >= 1
    with AnyReader([tmp_path / "kept.mcap"]) as reader:
        assert reader.topics["/points/panoptic"].msgcount == done


# ----- topics, --info and bad input ---------------------------------------------------------------


STRING = ("/chatter", "std_msgs/msg/String", "string data", {"data": "hello"})


def _two_topic_bag(path: Path) -> Path:
    fields, step, _ = LAYOUTS["velodyne"]
    rows = sample_rows(50, seed=3, intensity_max=1)
    data = pack(fields, step, rows)
    msgs = [("/front/points", cloud_dict(fields, step, data, 50, frame_id="front")),
            ("/rear/points", cloud_dict(fields, step, data, 50, frame_id="rear")),
            ("/front/points", cloud_dict(fields, step, data, 50, frame_id="front"))]
    return mcap_drive(path, msgs, extra=(STRING,))


def test_several_pointcloud2_topics_are_listed_with_counts_and_frame_ids(tmp_path, exported_small):
    bag = _two_topic_bag(tmp_path / "two.mcap")
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "out")
    assert r.exit_code != 0
    assert "2 sensor_msgs/msg/PointCloud2 topics; choose one with --topic" in r.output
    assert re.search(r"/front/points\s+sensor_msgs/msg/PointCloud2\s+2\s+front", r.output)
    assert re.search(r"/rear/points\s+sensor_msgs/msg/PointCloud2\s+1\s+rear", r.output)
    assert not (tmp_path / "out").exists()
    info = run("--info", bag)
    assert info.exit_code == 0 and re.search(r"/chatter\s+std_msgs/msg/String\s+1\s+-", info.stdout)
    assert "3 topics, 2 PointCloud2" in info.stdout
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "rear", "--topic", "/rear/points", "-q")
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "rear").iterdir())) == 1
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "x", "--topic", "/chatter")
    assert r.exit_code != 0 and "holds std_msgs/msg/String, not sensor_msgs/msg/PointCloud2" in r.output


def test_bag_without_pointcloud2(tmp_path, exported_small):
    bag = tmp_path / "chat.mcap"
    with open(bag, "wb") as f:
        w = mcap_ros2_writer.Writer(f)
        s = w.register_msgdef(STRING[1], STRING[2])
        for i in range(2):
            w.write_message(STRING[0], s, STRING[3], log_time=START_NS + i, publish_time=START_NS + i)
        w.finish()
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "out")
    assert r.exit_code != 0
    assert f"{bag}: no sensor_msgs/msg/PointCloud2 topic in this bag" in r.output
    assert re.search(r"/chatter\s+std_msgs/msg/String\s+2", r.output)


@pytest.mark.parametrize("name", ["drive.mcap", "drive.bag", "drive.db3"])
def test_truncated_bag_is_named_and_nothing_is_written(tmp_path, exported_small, drive_scans, name):
    whole = tmp_path / "whole" / name
    write_drive(whole, drive_scans)
    cut = tmp_path / name
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    r = run(cut, "-m", exported_small.onnx_path, "-o", tmp_path / "out")
    assert r.exit_code == 1
    assert f"{cut}: cannot read this bag (" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_message_without_x_is_that_frames_error_and_an_empty_cloud_is_labelled(tmp_path, exported_small, predictor):
    fields, step, _ = LAYOUTS["velodyne"]
    rows = sample_rows(40, seed=9, intensity_max=1)
    for r in rows:
        r["z"] = -1.0
    good = cloud_dict(fields, step, pack(fields, step, rows), 40)
    no_x = cloud_dict([f for f in fields if f.name != "x"], step, pack(fields, step, rows), 40)
    empty = cloud_dict(fields, step, b"", 0)
    bag = mcap_drive(tmp_path / "bad.mcap", [("/points", good), ("/points", no_x), ("/points", empty),
                                             ("/points", good)])
    out = tmp_path / "out"
    r = run(bag, "-m", exported_small.onnx_path, "-o", out)
    assert r.exit_code == 1
    assert re.search(r"error: .*bad\.mcap:/points#1 \(stamp [\d.]+\): no field \['x'\]", r.stderr), r.stderr
    assert "1 of 4 frames failed" in r.stderr and "3 frames → " in r.stdout
    names = sorted(p.name for p in out.iterdir())
    assert [n.split("_")[0] for n in names] == ["000000", "000002", "000003"]
    assert (out / names[1]).stat().st_size == 0  # the empty cloud: a label file of no points
    np.testing.assert_array_equal(read_label(out / names[0], num_points=40), predictor(expected(rows)).labels)
    res = tmp_path / "res.mcap"
    assert run(bag, "-m", exported_small.onnx_path, "-o", res, "-q").exit_code == 1
    with AnyReader([res]) as reader:
        widths = [reader.deserialize(raw, c.msgtype).width for c, _, raw in reader.messages()
                  if c.topic.endswith("panoptic")]
    assert widths == [40, 0, 40]


def test_drive_options_are_refused_for_scan_files(tmp_path, exported_small, drive_scans):
    scan = write_bin(tmp_path / "000000.bin", drive_scans[0])
    r = run(scan, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "--realtime", "--every", 2)
    assert r.exit_code == 2 and "--realtime, --every: for a bag input only" in r.output
    bag = tmp_path / "d.mcap"
    write_drive(bag, drive_scans[:1])
    r = run(bag, scan, "-m", exported_small.onnx_path, "-o", tmp_path / "out")
    assert r.exit_code == 2 and "give one bag alone as INPUT" in r.output
    r = run(bag, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "--jobs", 2)
    assert r.exit_code == 2 and "--jobs applies to scan files, not to a bag input" in r.output
    r = run(bag, "-m", exported_small.onnx_path)
    assert r.exit_code == 2 and "only --realtime runs without one" in r.output


def test_scan_synth_bag_from_a_sequence_folder(tmp_path, drive_scans):
    from scan.synth_cli import main as synth

    seq = tmp_path / "sequences" / "08"
    for i, s in enumerate(drive_scans[:2]):
        write_bin(seq / "velodyne" / f"{i:06d}.bin", s)
    r = CliRunner().invoke(synth, ["--bag", str(tmp_path / "d.bag"), "--from", str(seq), "--layout", "autoware",
                                   "--rate", "5"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "wrote 2 messages on /points (autoware layout, 5 Hz)" in r.stdout
    with AnyReader([tmp_path / "d.bag"]) as reader:
        msgs = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert [t for t, _ in msgs] == [START_NS, START_NS + 200_000_000]
    for (t, m), scan in zip(msgs, drive_scans):
        assert m.header.frame_id == "lidar" and m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t - STAMP_LAG_NS
        assert [f.name for f in m.fields][:4] == ["x", "y", "z", "intensity"] and m.point_step == 32
        pts = np.frombuffer(bytes(m.data), _fields_dtype(m))
        np.testing.assert_array_equal(pts["x"], scan[:, 0])
        np.testing.assert_array_equal(pts["intensity"], layout_points(scan, "autoware")[:, 3])


def test_drive_memory_study_runs_every_path(tmp_path):
    """benchmarks/drive_memory.py on a 3-frame drive: every path sees every frame; the loop's counts add up."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from drive_memory import main as study

    r = CliRunner().invoke(study, ["--frames", "3", "--distinct", "1", "--step", "64", "--rate", "10",
                                   "--work", str(tmp_path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    got = json.loads((tmp_path / "memory_labels_mcap_live.json").read_text())
    assert [v["frames"] for v in got.values()] == [3, 3, 3]
    live = got["live loop (replay)"]
    assert live["done"] + live["dropped"] == 3 and live["done"] >= 1
    assert all(v["first"] > 0 and v["last"] > 0 for v in got.values())
    assert len(list((tmp_path / "labels").iterdir())) == 3
