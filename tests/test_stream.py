"""The live loop (scan.runtime.stream): newest frame wins, nothing queues, counts add up.

The model is a real ``Predictor`` on the session's exported model whose call sleeps first, so it is
slower than the sensor. Timing assertions are structural (derived from the loop's own recorded
times and from the sleep, which only ever lengthens a call), never fixed figures, so a loaded
machine cannot make them fail.
"""

from __future__ import annotations

import threading
from pathlib import Path
import time

import numpy as np
import pytest

from scan.runtime.predictor import Predictor
from scan.runtime.stream import LatestFrameLoop

MODEL_S = 0.15   # the slow model's minimum time per frame
PERIOD_S = 0.10  # a 10 Hz sensor


class SlowPredictor(Predictor):
    """The real model, after a sleep: at least ``delay`` seconds a frame; records its calls."""

    def __init__(self, path, delay: float) -> None:
        super().__init__(path, threads=1)
        self.delay = delay
        self.calls: list[str] = []

    def __call__(self, points, *, name="points"):
        self.calls.append(name)
        time.sleep(self.delay)
        return super().__call__(points, name=name)


@pytest.fixture(scope="module")
def slow(exported_small):
    return SlowPredictor(exported_small.onnx_path, MODEL_S)


@pytest.fixture(scope="module")
def cloud(tiny_scans):
    return np.ascontiguousarray(tiny_scans[0][::8])  # ~700 points: the sleep dominates


def drive(loop: LatestFrameLoop, points: np.ndarray, frames: int, period: float) -> tuple[list[float], list[float]]:
    """Submit ``frames`` scans at ``period`` (as a sensor would); returns (how long each submit
    took, the time just after each submit returned)."""
    t0 = time.perf_counter()
    took, after = [], []
    for i in range(frames):
        delay = t0 + i * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        s = time.perf_counter()
        loop.submit(points, stamp=i)
        after.append(time.perf_counter())
        took.append(after[-1] - s)
    return took, after


def test_slow_model_at_10_hz_drops_frames_and_bounds_latency(slow, cloud):
    n = 30
    results = []
    loop = LatestFrameLoop(slow, on_result=results.append)
    t0 = time.perf_counter()
    took, after = drive(loop, cloud, n, PERIOD_S)
    totals = loop.close()
    elapsed = time.perf_counter() - t0
    # The counts add up and nothing is left in the loop.
    assert totals.frames_in == n and totals.waiting == 0 and totals.running == 0 and totals.failed == 0
    assert totals.done + totals.dropped == n and len(results) == totals.done
    # The worker is serial and every call sleeps MODEL_S, so it did at most this many; the rest dropped.
    assert totals.done * MODEL_S <= elapsed + 1e-3
    assert totals.dropped >= n - (elapsed / MODEL_S + 1) and totals.dropped_overtaken == totals.dropped > 0
    stamps = [r.stamp for r in results]
    assert stamps == sorted(stamps) and stamps[-1] == n - 1  # in order, and the last frame is never lost
    # No queue: no frame started after a newer one had been submitted (the newest always wins) ...
    for r in results:
        assert all(r.started <= after[j] for j in range(r.stamp + 1, n)), r.stamp
    # ... so a frame waits at most until the next one arrives, and its latency is at most its own
    # model time plus that gap; over the run: under one model time plus one sensor period (both as
    # they really were here: the producer's gaps stretch on a loaded machine).
    gaps = np.diff(after)
    model = max(r.finished - r.started for r in results)
    for r in results[:-1]:
        assert r.latency_ms <= (r.finished - r.started + after[r.stamp + 1] - r.submitted) * 1e3 + 1e-6
        assert r.latency_ms <= (model + gaps.max()) * 1e3 + 1e-6
    assert totals.latency_max_ms == pytest.approx(max(r.latency_ms for r in results))
    assert totals.latency_p50_ms <= totals.latency_p95_ms <= totals.latency_max_ms
    assert set(results[0].timings) == {"wait", "preprocess", "graph", "postprocess"}
    assert results[0].timings["wait"] == pytest.approx(results[0].wait_ms)
    # submit never waits for the model.
    assert max(took) < MODEL_S / 2, took


def test_deadline_drops_a_stale_frame(exported_small, cloud):
    slow = SlowPredictor(exported_small.onnx_path, 0.3)
    results = []
    loop = LatestFrameLoop(slow, deadline_ms=100, on_result=results.append)
    loop.submit(cloud, stamp="first")
    while loop.totals().running == 0:  # the worker holds the first frame for at least 0.3 s ...
        time.sleep(0.005)
    loop.submit(cloud, stamp="stale")  # ... so this one waits longer than the deadline
    totals = loop.close()
    assert totals.frames_in == 2 and totals.done == 1 and totals.dropped_stale == 1 and totals.dropped == 1
    assert [r.stamp for r in results] == ["first"]
    assert results[0].wait_ms <= 100


def test_a_failing_frame_is_counted_and_the_loop_goes_on(predictor, cloud):
    results = []
    with LatestFrameLoop(predictor, on_result=results.append) as loop:
        loop.submit(np.zeros((5, 3), np.float32), stamp="bad")  # three columns: the input contract refuses it
        while loop.totals().done + loop.totals().failed < 1:
            time.sleep(0.005)
        loop.submit(cloud, stamp="good")
    totals = loop.totals()
    assert (totals.failed, totals.done, totals.frames_in) == (1, 1, 2)
    bad, good = results
    assert bad.error and "stream#0" in bad.error and bad.result is None
    np.testing.assert_array_equal(good.result.labels, predictor(cloud).labels)


def test_submit_from_many_threads_counts_every_frame(predictor, cloud):
    loop = LatestFrameLoop(predictor)
    threads = [threading.Thread(target=lambda: [loop.submit(cloud) for _ in range(25)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    totals = loop.close()
    assert totals.frames_in == 100 and totals.done + totals.dropped + totals.failed == 100
    assert totals.done >= 1
    with pytest.raises(RuntimeError, match="after close"):
        loop.submit(cloud)


def _docs_block(page: str, heading: str) -> str:
    """The first ```python block after ``heading`` in the Markdown file ``page`` of the repository."""
    text = (Path(__file__).resolve().parents[1] / page).read_text()
    after = text[text.index(heading):]
    return after.split("```python\n", 1)[1].split("```", 1)[0]


def test_ros2_node_callback_with_rosbags_message_classes(tiny_scans):
    """docs/drives.md's "In a ROS 2 node" callback, run as printed with rosbags' ROS 2 message classes
    in place of sensor_msgs' (rclpy is the only thing left out)."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    from rosbags.typesys import Stores, get_typestore

    from scan.synth_bag import DRIVERS, driver_cloud

    store = get_typestore(Stores.ROS2_HUMBLE)
    t = {k.rsplit("/", 1)[1]: v for k, v in store.types.items() if k.startswith(("sensor_msgs", "std_msgs",
                                                                                     "builtin_interfaces"))}
    published = []
    ns = {"PointCloud2": t["PointCloud2"], "PointField": t["PointField"], "publish": published.append,
          "as_data": lambda cloud: cloud.view(np.uint8).reshape(-1)}
    exec(compile(_docs_block("docs/drives.md", "## In a ROS 2 node"), "docs/drives.md", "exec"), ns)
    layout = DRIVERS["velodyne"]
    msgs = []
    for i, scan in enumerate(tiny_scans[:2]):
        cloud = driver_cloud(scan, "velodyne")
        header = t["Header"](stamp=t["Time"](sec=100 + i, nanosec=7), frame_id="velodyne")
        msgs.append(t["PointCloud2"](
            header=header, height=1, width=len(scan), is_bigendian=False, point_step=layout.point_step,
            row_step=layout.point_step * len(scan), is_dense=True, data=cloud.view(np.uint8).reshape(-1),
            fields=[t["PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in layout.fields]))
    for k, msg in enumerate(msgs):
        ns["on_cloud"](msg)
        while len(published) < k + 1 and ns["loop"].totals().done + ns["loop"].totals().dropped < k + 1:
            time.sleep(0.01)
    ns["loop"].close()
    assert ns["loop"].totals().done == 2 and len(published) == 2
    ref = Predictor(intensity_scale=1 / 255, threads=2)
    for msg, out, scan in zip(msgs, published, tiny_scans):
        back = store.deserialize_cdr(store.serialize_cdr(out, "sensor_msgs/msg/PointCloud2"),
                                     "sensor_msgs/msg/PointCloud2")
        assert back.header.stamp == msg.header.stamp and back.header.frame_id == "velodyne"
        pts = np.frombuffer(bytes(back.data), np.dtype({"names": [f.name for f in back.fields],
                                                        "formats": ["<f4"] * 4 + ["<u2", "<u4", "<f4"],
                                                        "offsets": [f.offset for f in back.fields],
                                                        "itemsize": back.point_step}))
        want = ref(driver_cloud_points(scan))
        np.testing.assert_array_equal(pts["label"], want.semantic)
        np.testing.assert_array_equal(pts["instance"], want.instance)


def driver_cloud_points(scan: np.ndarray) -> np.ndarray:
    """The velodyne layout's x, y, z, intensity (reflectance x 255) of a synthetic scan."""
    out = scan.copy()
    out[:, 3] = scan[:, 3] * np.float32(255)
    return out
