"""PointCloud2-layout buffers and structured arrays → float32[N, 4], on the byte layouts of common drivers.

Each layout is built here byte by byte with ``struct`` (an oracle independent of the adapter's numpy
dtypes): offsets, point_step, row padding, endianness and NaN rows of organised clouds as the
drivers publish them.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from helpers import LAYOUTS, expected, pack, sample_rows

from scan.runtime.pointcloud2 import PointField, from_pointcloud2, from_pointcloud2_msg, from_structured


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
