"""PointCloud2 <-> numpy: every datatype, both byte orders, layouts, NaN masks, rclpy and rosbags."""
from __future__ import annotations

import array
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.pointcloud2 import (
    create_cloud,
    read_cloud,
    read_scan,
    relative_time,
    sec_to_stamp_parts,
    stamp_to_ns,
    stamp_to_sec,
)

rclpy_msgs = pytest.importorskip("sensor_msgs.msg")
std_msgs = pytest.importorskip("std_msgs.msg")

TS = get_typestore(Stores.ROS2_HUMBLE)
RB_CLOUD = TS.types["sensor_msgs/msg/PointCloud2"]
RB_FIELD = TS.types["sensor_msgs/msg/PointField"]
RB_HEADER = TS.types["std_msgs/msg/Header"]
RB_TIME = TS.types["builtin_interfaces/msg/Time"]

DTYPES = [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64]
STRUCT_CODES = {np.int8: "b", np.uint8: "B", np.int16: "h", np.uint16: "H", np.int32: "i",
                np.uint32: "I", np.float32: "f", np.float64: "d"}


def rclpy_header(sec: int = 1_700_000_000, nanosec: int = 250_000_000, frame: str = "lidar"):
    header = std_msgs.Header(frame_id=frame)
    header.stamp.sec, header.stamp.nanosec = sec, nanosec
    return header


def rb_header(sec: int = 1_700_000_000, nanosec: int = 250_000_000, frame: str = "lidar"):
    return RB_HEADER(stamp=RB_TIME(sec=sec, nanosec=nanosec), frame_id=frame)


def raw_msg(fields, data, *, width, height=1, point_step, row_step=None, bigendian=False,
            sec=1_700_000_000, nanosec=0):
    """A duck-typed PointCloud2 for layouts create_cloud never writes (padding, gaps, reordering)."""
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id="lidar"),
        height=height, width=width, point_step=point_step,
        row_step=width * point_step if row_step is None else row_step,
        is_bigendian=bigendian, is_dense=False, data=data,
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
    )


def extremes(dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        info = np.finfo(dtype)
        return np.array([0, -1.5, info.max, info.min, info.tiny, 3.25], dtype=dtype)
    info = np.iinfo(dtype)
    return np.array([0, 1, info.max, info.min, info.max - 1, 7], dtype=dtype)


@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("dtype", DTYPES)
def test_every_datatype_round_trips_with_exact_wire_bytes(dtype, bigendian):
    values = extremes(dtype)
    msg = create_cloud(rclpy_header(), {"v": values}, cloud_type=rclpy_msgs.PointCloud2,
                       field_type=rclpy_msgs.PointField, is_bigendian=bigendian)
    assert msg.fields[0].datatype == DTYPES.index(dtype) + 1
    # Wire bytes checked against struct, independent of numpy's byte-order handling.
    expected = struct.pack((">" if bigendian else "<") + STRUCT_CODES[dtype] * len(values), *values.tolist())
    assert bytes(msg.data) == expected
    out = read_cloud(msg)["v"]
    assert out.dtype == np.dtype(dtype) and out.dtype.isnative
    np.testing.assert_array_equal(out, values)


@pytest.mark.parametrize("bigendian", [False, True])
def test_count_greater_than_one_is_a_subarray_column(bigendian):
    rgb = np.arange(15, dtype=np.uint16).reshape(5, 3)
    x = np.linspace(0, 1, 5, dtype=np.float64)
    msg = create_cloud(rb_header(), {"x": x, "rgb": rgb}, cloud_type=RB_CLOUD, field_type=RB_FIELD,
                       is_bigendian=bigendian)
    assert [(f.name, f.offset, f.count) for f in msg.fields] == [("x", 0, 1), ("rgb", 8, 3)]
    assert msg.point_step == 14
    cols = read_cloud(msg)
    assert cols["rgb"].shape == (5, 3)
    np.testing.assert_array_equal(cols["rgb"], rgb)
    np.testing.assert_array_equal(cols["x"], x)


def test_point_step_padding_gaps_and_field_order():
    # Velodyne-like layout: x y z <pad 4> intensity ring <pad>, point_step 32, fields listed out of order.
    n, step = 4, 32
    buf = bytearray(b"\xee" * (n * step))
    for i in range(n):
        struct.pack_into("<fff", buf, i * step, i, 10 + i, 20 + i)
        struct.pack_into("<fH", buf, i * step + 16, 0.5 * i, 60 + i)
    fields = [("intensity", 16, 7, 1), ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("ring", 20, 4, 1)]
    cols = read_cloud(raw_msg(fields, bytes(buf), width=n, point_step=step))
    assert list(cols) == ["intensity", "x", "y", "z", "ring"]
    np.testing.assert_array_equal(cols["x"], np.arange(n, dtype=np.float32))
    np.testing.assert_array_equal(cols["z"], 20 + np.arange(n, dtype=np.float32))
    np.testing.assert_array_equal(cols["ring"], 60 + np.arange(n, dtype=np.uint16))
    np.testing.assert_array_equal(cols["intensity"], 0.5 * np.arange(n, dtype=np.float32))


@pytest.mark.parametrize("bigendian", [False, True])
def test_row_step_padding_and_organised_shape(bigendian):
    height, width, step, pad = 3, 4, 8, 5
    row_step = width * step + pad
    buf = bytearray(b"\xab" * (height * row_step))  # padding bytes are garbage on purpose
    order = ">" if bigendian else "<"
    for r in range(height):
        for c in range(width):
            struct.pack_into(order + "fi", buf, r * row_step + c * step, r * 10.0 + c, -(r * 10 + c))
    fields = [("x", 0, 7, 1), ("id", 4, 5, 1)]
    msg = raw_msg(fields, bytes(buf), width=width, height=height, point_step=step, row_step=row_step,
                  bigendian=bigendian)
    grid = read_cloud(msg, organized=True)
    assert grid["x"].shape == (height, width)  # (height, width), not sensor_msgs_py's (width, height)
    expected = (np.arange(height)[:, None] * 10 + np.arange(width)[None, :]).astype(np.float32)
    np.testing.assert_array_equal(grid["x"], expected)
    np.testing.assert_array_equal(grid["id"], -expected.astype(np.int32))
    flat = read_cloud(msg)
    np.testing.assert_array_equal(flat["x"], expected.reshape(-1))
    # The last row's trailing padding may be absent from the buffer.
    msg.data = bytes(buf[: (height - 1) * row_step + width * step])
    np.testing.assert_array_equal(read_cloud(msg, organized=True)["x"], expected)


def test_organised_create_cloud_round_trip():
    xyz = np.arange(2 * 5 * 3, dtype=np.float32).reshape(10, 3)
    msg = create_cloud(rclpy_header(), {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, height=2,
                       cloud_type=rclpy_msgs.PointCloud2, field_type=rclpy_msgs.PointField)
    assert (msg.height, msg.width, msg.row_step) == (2, 5, 5 * 12)
    grid = read_cloud(msg, organized=True)
    np.testing.assert_array_equal(grid["y"], xyz[:, 1].reshape(2, 5))
    with pytest.raises(UserError, match="height 3"):
        create_cloud(rclpy_header(), {"x": xyz[:, 0]}, height=3,
                     cloud_type=rclpy_msgs.PointCloud2, field_type=rclpy_msgs.PointField)


def test_skip_nans_masks_every_float_column_and_component():
    n = 6
    x = np.arange(n, dtype=np.float32)
    intensity = np.ones(n, dtype=np.float64)
    intensity[1] = np.nan  # NaN outside x, y, z still drops the point
    normal = np.zeros((n, 3), dtype=np.float32)
    normal[3, 2] = np.inf  # one bad component of a count=3 field
    ring = np.arange(n, dtype=np.uint16)
    msg = create_cloud(rb_header(), {"x": x, "intensity": intensity, "normal": normal, "ring": ring},
                       cloud_type=RB_CLOUD, field_type=RB_FIELD)
    assert msg.is_dense is False
    cols = read_cloud(msg, skip_nans=True)
    for name in cols:
        assert len(cols[name]) == n - 2
    np.testing.assert_array_equal(cols["ring"], [0, 2, 4, 5])
    np.testing.assert_array_equal(cols["x"], [0, 2, 4, 5])
    # Requesting a subset still masks on all float columns of the message.
    np.testing.assert_array_equal(read_cloud(msg, fields=["ring"], skip_nans=True)["ring"], [0, 2, 4, 5])
    assert len(read_cloud(msg)["x"]) == n
    with pytest.raises(ValueError):
        read_cloud(msg, skip_nans=True, organized=True)


def test_read_only_buffer_is_never_written_and_reads_are_zero_copy():
    x = np.arange(8, dtype=np.float32)
    msg = create_cloud(rb_header(), {"x": x, "y": x, "z": x}, cloud_type=RB_CLOUD, field_type=RB_FIELD)
    data = msg.data.copy()
    data.flags.writeable = False  # what rosbags hands out
    msg.data = data
    before = data.tobytes()
    cols = read_cloud(msg)
    assert np.shares_memory(cols["x"], data)  # zero copy for a native-endian, unpadded cloud
    assert not cols["x"].flags.writeable
    scan = read_scan(msg)
    scan.xyz += 1  # read_scan returns its own arrays
    assert data.tobytes() == before
    # A writable caller buffer is neither made read-only nor writable through the returned views.
    for owned in (array.array("B", before), np.frombuffer(bytearray(before), dtype=np.uint8)):
        msg.data = owned
        cols = read_cloud(msg)
        assert not cols["x"].flags.writeable
        assert getattr(owned, "flags", np.ones(1).flags).writeable  # the owner's array keeps its flag
        owned[15] = 0x7F  # x[1]'s top byte: its owner can still write, and the views see it (zero copy)
        assert cols["x"][1] == np.inf and bytes(owned[:12]) == before[:12]


def test_bad_layouts_raise_scan_errors():
    fields = [("x", 0, 7, 1)]
    with pytest.raises(ScanError, match="data has 8 bytes"):
        read_cloud(raw_msg(fields, b"\0" * 8, width=3, point_step=4))
    with pytest.raises(ScanError, match="unknown datatype 9"):
        read_cloud(raw_msg([("x", 0, 9, 1)], b"\0" * 4, width=1, point_step=4))
    with pytest.raises(ScanError, match="does not fit in point_step"):
        read_cloud(raw_msg([("x", 2, 7, 1)], b"\0" * 4, width=1, point_step=4))
    with pytest.raises(ScanError, match="'w'"):
        read_cloud(raw_msg(fields, b"\0" * 4, width=1, point_step=4), fields=["w"])
    with pytest.raises(UserError, match="'bad'"):
        create_cloud(rb_header(), {"bad": np.zeros(3, np.int64)}, cloud_type=RB_CLOUD, field_type=RB_FIELD)
    assert read_cloud(raw_msg(fields, b"", width=0, point_step=4))["x"].shape == (0,)


def scan_arrays(n: int = 50) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "x": rng.normal(size=n).astype(np.float32),
        "y": rng.normal(size=n).astype(np.float32),
        "z": rng.normal(size=n).astype(np.float32),
        "intensity": rng.uniform(size=n).astype(np.float32),
        "ring": (np.arange(n) % 32).astype(np.uint16),
    }


def test_read_scan_missing_axis_names_the_field():
    arrays = scan_arrays()
    del arrays["z"]
    msg = create_cloud(rb_header(), arrays, cloud_type=RB_CLOUD, field_type=RB_FIELD)
    with pytest.raises(ScanError, match="'z'"):
        read_scan(msg)


def test_read_scan_drops_only_rows_with_nonfinite_coordinates():
    arrays = scan_arrays(10)
    arrays["x"][2] = np.nan
    arrays["z"][3] = -np.inf
    arrays["intensity"][5] = np.inf
    arrays["time"] = np.linspace(0, 0.09, 10).astype(np.float32)
    arrays["time"][7] = np.nan
    msg = create_cloud(rb_header(), arrays, cloud_type=RB_CLOUD, field_type=RB_FIELD)
    xyz, intensity, ring, time = read_scan(msg)
    keep = np.array([i for i in range(10) if i not in (2, 3)])  # a bad intensity or time keeps the point
    assert xyz.shape == (8, 3) and xyz.dtype == np.float32 and xyz.flags.c_contiguous
    np.testing.assert_array_equal(xyz[:, 1], arrays["y"][keep])
    np.testing.assert_array_equal(intensity, arrays["intensity"][keep])
    np.testing.assert_array_equal(ring, arrays["ring"][keep])
    assert ring.dtype == np.uint16 and time.dtype == np.float64
    np.testing.assert_allclose(time, arrays["time"][keep].astype(np.float64))  # NaN stays NaN


def test_nan_intensity_everywhere_keeps_every_point():
    arrays = scan_arrays(50)
    arrays["intensity"][:] = np.nan
    scan = read_scan(create_cloud(rb_header(), arrays, cloud_type=RB_CLOUD, field_type=RB_FIELD))
    assert len(scan.xyz) == 50 and np.isnan(scan.intensity).all()


def test_read_scan_intensity_alias_and_optional_fields():
    arrays = scan_arrays(5)
    arrays["reflectivity"] = np.arange(5, dtype=np.uint16)
    del arrays["intensity"], arrays["ring"]
    scan = read_scan(create_cloud(rb_header(), arrays, cloud_type=RB_CLOUD, field_type=RB_FIELD))
    np.testing.assert_array_equal(scan.intensity, np.arange(5, dtype=np.float32))
    assert scan.ring is None and scan.time is None


SEC, NSEC = 1_700_000_000, 123_456_789
STAMP_NS = SEC * 1_000_000_000 + NSEC
REL = np.array([0.0, 0.0125, 0.05, 0.0999])  # seconds after the stamp


@pytest.mark.parametrize(
    "name, values, atol",
    [
        ("time", REL.astype(np.float32), 1e-8),  # Velodyne: float32 s relative
        ("timestamp", SEC + NSEC * 1e-9 + REL, 1e-6),  # Hesai/Robosense: float64 absolute s
        ("t", np.round(REL * 1e9).astype(np.uint32), 0),  # Ouster: uint32 ns relative
        ("timestamp", (STAMP_NS + np.round(REL * 1e9)).astype(np.float64), 1e-6),  # float64 absolute ns
        ("t", np.round(REL * 1e6).astype(np.int32), 0),  # int µs relative
    ],
)
def test_time_fields_become_seconds_relative_to_stamp(name, values, atol):
    arrays = scan_arrays(len(values))
    arrays[name] = values
    msg = create_cloud(rb_header(SEC, NSEC), arrays, cloud_type=RB_CLOUD, field_type=RB_FIELD)
    time = read_scan(msg).time
    expected = values.astype(np.float64) if name == "time" else REL
    np.testing.assert_allclose(time, expected, rtol=0, atol=max(atol, 1e-12))


def test_relative_time_uint64_absolute_nanoseconds_is_exact():
    # PointField has no 64-bit integer type, but readers hand relative_time such columns directly.
    ns = np.array([STAMP_NS, STAMP_NS + 1, STAMP_NS + 99_999_999], dtype=np.uint64)
    np.testing.assert_array_equal(relative_time(ns, STAMP_NS), [0.0, 1e-9, 0.099999999])
    np.testing.assert_array_equal(relative_time(ns.astype(np.int64) - STAMP_NS, STAMP_NS), [0.0, 1e-9, 0.099999999])


def test_relative_time_with_small_simulator_stamps():
    # Stamps near zero (a simulator) must not turn relative seconds into "absolute" ones.
    rel = np.linspace(0.0, 0.1, 11)
    for stamp in (0.0, 0.1, 0.3, 1.05, 5.0):
        np.testing.assert_allclose(relative_time(rel, round(stamp * 1e9)), rel)
    for stamp in (0.1, 0.3, 1.05, 5.0):  # absolute times are still recognised near the stamp
        np.testing.assert_allclose(relative_time(stamp + rel, round(stamp * 1e9)), rel, atol=1e-12)


def test_stamp_helpers_are_exact():
    assert sec_to_stamp_parts(1.5) == (1, 500_000_000)
    assert sec_to_stamp_parts(0.1) == (0, 100_000_000)
    assert sec_to_stamp_parts(1.9999999999) == (2, 0)
    assert sec_to_stamp_parts(1_317_384_506.123456) == (1_317_384_506, 123_456_001)  # float64 ulp ~2e-7
    stamp = RB_TIME(sec=12, nanosec=3)
    assert stamp_to_ns(stamp) == 12_000_000_003
    assert stamp_to_sec(stamp) == pytest.approx(12.000000003, abs=1e-12)
    with pytest.raises(ValueError):
        sec_to_stamp_parts(-1.0)


def assert_same_cloud(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype
        np.testing.assert_array_equal(a[name], b[name])


@pytest.mark.parametrize("bigendian", [False, True])
def test_rclpy_numpy_rosbags_round_trip_through_both_serialisers(bigendian):
    from rclpy.serialization import deserialize_message, serialize_message

    arrays = scan_arrays(64)
    arrays["t"] = (np.arange(64) * 1_000_000).astype(np.uint32)
    arrays["normal"] = np.ones((64, 3), dtype=np.float64)
    original = create_cloud(rclpy_header(), arrays, cloud_type=rclpy_msgs.PointCloud2,
                            field_type=rclpy_msgs.PointField, is_bigendian=bigendian)
    # rclpy CDR round trip
    wire = serialize_message(original)
    back = deserialize_message(wire, rclpy_msgs.PointCloud2)
    assert_same_cloud(read_cloud(back), arrays)
    # rclpy's CDR bytes read by rosbags: the two stacks agree on the wire format
    from_rclpy = TS.deserialize_cdr(wire, RB_CLOUD.__msgtype__)
    assert_same_cloud(read_cloud(from_rclpy), arrays)
    assert from_rclpy.header.stamp.nanosec == 250_000_000
    # numpy -> rosbags message -> CDR -> rosbags -> numpy
    stamp = original.header.stamp
    rb = create_cloud(rb_header(stamp.sec, stamp.nanosec), read_cloud(original), cloud_type=RB_CLOUD,
                      field_type=RB_FIELD, is_bigendian=bigendian)
    rb_back = TS.deserialize_cdr(TS.serialize_cdr(rb, RB_CLOUD.__msgtype__), RB_CLOUD.__msgtype__)
    assert_same_cloud(read_cloud(rb_back), arrays)
    assert bytes(rb_back.data) == bytes(original.data)
    scan_rclpy, scan_rb = read_scan(back), read_scan(rb_back)
    np.testing.assert_array_equal(scan_rclpy.xyz, scan_rb.xyz)
    np.testing.assert_array_equal(scan_rclpy.time, np.arange(64) / 1e3)
