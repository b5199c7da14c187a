"""PointCloud2-layout buffers and structured arrays → float32[N, 4], on the byte layouts of common drivers.

Each layout is built here byte by byte with ``struct`` (an oracle independent of the adapter's numpy
dtypes): offsets, point_step, row padding, endianness and NaN rows of organised clouds as the
drivers publish them.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from scan.runtime.pointcloud2 import PointField, from_pointcloud2, from_pointcloud2_msg, from_structured

F32, F64, U8, U16, U32 = 7, 8, 2, 4, 6
#: struct codes of the PointField datatypes.
CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def pack(fields: list[PointField], point_step: int, rows: list[dict[str, float]], *, big: bool = False) -> bytes:
    """Bytes of points laid out as the fields say (zero padding between fields)."""
    out = bytearray()
    endian = ">" if big else "<"
    for row in rows:
        buf = bytearray(point_step)
        for f in fields:
            value = row.get(f.name, 0)
            code = CODES[f.datatype]
            struct.pack_into(endian + code, buf, f.offset, value if code in "fd" else int(value))
        out += buf
    return bytes(out)


def sample_rows(n: int, seed: int, intensity_max: float) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    inten = rng.integers(0, int(intensity_max) + 1, n)
    return [{"x": float(x), "y": float(y), "z": float(z), "intensity": float(i), "ring": k % 32,
             "time": 0.001 * k, "t": k * 1000, "reflectivity": 7, "ambient": 3, "range": 12345, "timestamp": 1.5e9,
             "tag": 16, "line": k % 6, "return_type": 1, "channel": k % 128, "azimuth": 0.1, "elevation": -0.2,
             "distance": 10.0, "time_stamp": k}
            for k, ((x, y, z), i) in enumerate(zip(xyz, inten))]


def expected(rows: list[dict[str, float]]) -> np.ndarray:
    return np.array([[r["x"], r["y"], r["z"], r["intensity"]] for r in rows], np.float32)


LAYOUTS = {
    # velodyne_pointcloud PointXYZIRT: x y z intensity float32, ring uint16, time float32 (22 bytes).
    "velodyne": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                  PointField("intensity", 12, F32), PointField("ring", 16, U16), PointField("time", 18, F32)], 22, 255),
    # ouster_ros: x y z at 0, 4, 8, padding, intensity float32 at 16, t uint32, reflectivity uint16,
    # ring uint16, ambient uint16, range uint32, 48-byte point step (photon counts up to thousands).
    "ouster": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                PointField("intensity", 16, F32), PointField("t", 20, U32), PointField("reflectivity", 24, U16),
                PointField("ring", 26, U16), PointField("ambient", 28, U16), PointField("range", 32, U32)], 48, 5939),
    # Hesai: x y z intensity float32, timestamp float64, ring uint16: packed 26 bytes.
    "hesai": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
               PointField("intensity", 12, F32), PointField("timestamp", 16, F64), PointField("ring", 24, U16)],
              26, 255),
    # Livox ROS driver (PointXYZRTL-style): x y z intensity float32, tag uint8, line uint8, timestamp float64: 26 bytes.
    "livox": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
               PointField("intensity", 12, F32), PointField("tag", 16, U8), PointField("line", 17, U8),
               PointField("timestamp", 18, F64)], 26, 255),
    # Autoware XYZIRCAEDT: intensity uint8, return_type uint8, channel uint16, azimuth, elevation,
    # distance float32, time_stamp uint32: 32 bytes.
    "autoware": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                  PointField("intensity", 12, U8), PointField("return_type", 13, U8), PointField("channel", 14, U16),
                  PointField("azimuth", 16, F32), PointField("elevation", 20, F32), PointField("distance", 24, F32),
                  PointField("time_stamp", 28, U32)], 32, 255),
}


@pytest.mark.parametrize("driver", list(LAYOUTS))
@pytest.mark.parametrize("big", [False, True])
def test_driver_layouts(driver, big):
    fields, step, imax = LAYOUTS[driver]
    rows = sample_rows(97, seed=len(driver), intensity_max=imax)
    data = pack(fields, step, rows, big=big)
    got = from_pointcloud2(data, fields, point_step=step, width=len(rows), is_bigendian=big, source=driver)
    assert got.dtype == np.float32 and got.shape == (97, 4)
    np.testing.assert_array_equal(got, expected(rows))


def test_organised_cloud_with_row_padding_and_nan_rows():
    fields, step, _ = LAYOUTS["ouster"]
    h, w, pad = 4, 8, 16
    rows = sample_rows(h * w, seed=5, intensity_max=5939)
    for k in range(w):  # row 2 has no returns: NaN, as organised clouds publish them
        rows[2 * w + k].update(x=float("nan"), y=float("nan"), z=float("nan"))
    data = b"".join(pack(fields, step, rows[r * w:(r + 1) * w]) + b"\xee" * pad for r in range(h))
    msg = SimpleNamespace(data=data, fields=fields, point_step=step, row_step=w * step + pad, height=h, width=w,
                          is_bigendian=False)
    got = from_pointcloud2_msg(msg)
    assert got.shape == (h * w, 4)
    import array  # rclpy hands the data over as array.array('B'), other bindings as a list of ints
    for wrapped in (array.array("B", data), list(data)):
        np.testing.assert_array_equal(from_pointcloud2_msg(SimpleNamespace(**{**vars(msg), "data": wrapped})), got)
    want = expected(rows)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_array_equal(got[~np.isnan(want[:, 0])], want[~np.isnan(want[:, 0])])


def test_bad_layouts_are_named():
    fields, step, _ = LAYOUTS["velodyne"]
    with pytest.raises(ValueError, match=r"lidar: 44 bytes of data, the layout needs 66"):
        from_pointcloud2(bytes(44), fields, point_step=step, width=3, source="lidar")
    with pytest.raises(ValueError, match=r"field 'time' \(offset 18, 4 bytes\) does not fit in point_step 20"):
        from_pointcloud2(bytes(40), fields, point_step=20, width=2)
    with pytest.raises(ValueError, match="unknown datatype 9"):
        from_pointcloud2(bytes(8), [PointField("x", 0, 9)], point_step=8, width=1)
    with pytest.raises(ValueError, match=r"no intensity field .*fields: \['x', 'y', 'z'\]"):
        from_pointcloud2(bytes(12), fields[:3], point_step=12, width=1)
    got = from_pointcloud2(bytes(12), fields[:3], point_step=12, width=1, allow_no_intensity=True)
    np.testing.assert_array_equal(got, [[0, 0, 0, 0]])


def test_structured_arrays():
    rec = np.zeros((2, 3), [("X", ">f8"), ("intensity", "u2"), ("y", "<f4"), ("z", "i2"), ("ring", "u1")])
    rec["X"] = np.arange(6).reshape(2, 3) + 0.5
    rec["y"], rec["z"], rec["intensity"] = -1.25, 3, 1000
    got = from_structured(rec)
    np.testing.assert_array_equal(got, [[i + 0.5, -1.25, 3, 1000] for i in range(6)])
    got = from_structured(rec, intensity_field="ring")
    assert (got[:, 3] == 0).all()
    with pytest.raises(ValueError, match=r"no field \['z'\]"):
        from_structured(np.zeros(3, [("x", "f4"), ("y", "f4")]))
    with pytest.raises(ValueError, match="not a structured array"):
        from_structured(np.zeros((3, 4), np.float32))
