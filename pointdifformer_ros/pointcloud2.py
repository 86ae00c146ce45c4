"""sensor_msgs/PointCloud2 <-> numpy, without sensor_msgs_py.

Works on messages from rclpy (``data`` is ``array.array('B')``) and from rosbags (``data`` is a
read-only ``np.uint8`` array) alike, since both expose the same attribute names. Reading is
zero-copy where the layout allows it and never writes to (or needs a writable) input buffer.

Differences from ``sensor_msgs_py.point_cloud2``: organised clouds reshape to (height, width),
``skip_nans`` masks on every floating-point column (not only x, y, z), and rows padded beyond
``width * point_step`` (``row_step``) are honoured.
"""
from __future__ import annotations

import array
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError

# sensor_msgs/PointField datatype constants -> numpy base type.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
_DATATYPE_OF: dict[tuple[str, int], int] = {(dt.kind, dt.itemsize): k for k, dt in _DATATYPES.items()}

INTENSITY_NAMES = ("intensity", "reflectivity", "i")
RING_NAMES = ("ring",)
TIME_NAMES = ("time", "t", "timestamp")

NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------- stamps


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (``sec``, ``nanosec``)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp_parts(ns: int) -> tuple[int, int]:
    """(sec, nanosec) of integer nanoseconds: the inverse of :func:`stamp_to_ns`."""
    return int(ns) // NS_PER_S, int(ns) % NS_PER_S


def stamp_to_sec(stamp: Any) -> float:
    """Seconds (float) of a builtin_interfaces/Time (``sec``, ``nanosec``)."""
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


def sec_to_stamp_parts(sec: float) -> tuple[int, int]:
    """Split non-negative seconds into (sec, nanosec), rounding to the nearest nanosecond."""
    if not math.isfinite(sec) or sec < 0:
        raise ValueError(f"stamp must be a finite, non-negative number of seconds, got {sec!r}")
    whole = math.floor(sec)
    # sec - floor(sec) is exact in binary floating point, so only the fraction is rounded.
    nanosec = round((sec - whole) * NS_PER_S)
    if nanosec >= NS_PER_S:
        whole, nanosec = whole + 1, nanosec - NS_PER_S
    return int(whole), int(nanosec)


# --------------------------------------------------------------------------- reading


def cloud_dtype(msg: Any) -> np.dtype:
    """Structured numpy dtype of one point (itemsize = ``point_step``) from ``msg.fields``."""
    order = ">" if msg.is_bigendian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    point_step = int(msg.point_step)
    for field in msg.fields:
        name = str(field.name)
        base = _DATATYPES.get(int(field.datatype))
        if base is None:
            raise ScanError(f"PointCloud2 field {name!r} has unknown datatype {int(field.datatype)}")
        if name in names:
            raise ScanError(f"PointCloud2 field {name!r} appears more than once")
        count = int(field.count)
        if count < 1:
            raise ScanError(f"PointCloud2 field {name!r} has count {count}; it must be >= 1")
        offset = int(field.offset)
        base = base.newbyteorder(order)
        if offset + base.itemsize * count > point_step:
            raise ScanError(
                f"PointCloud2 field {name!r} (offset {offset}, {count} x {base.itemsize} bytes) "
                f"does not fit in point_step {point_step}"
            )
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _byte_view(data: Any) -> np.ndarray:
    """Read-only uint8 view of ``msg.data`` (bytes, array.array, memoryview, ndarray or list)."""
    if isinstance(data, (np.ndarray, list, tuple)):
        buf = np.asarray(data, dtype=np.uint8).reshape(-1)  # no copy for a uint8 array (rosbags)
    else:
        buf = np.frombuffer(data, dtype=np.uint8)
    buf = buf.view()  # own flags object: never flips the caller's array to read-only
    buf.flags.writeable = False
    return buf


def _structured(msg: Any, dtype: np.dtype) -> np.ndarray:
    """The cloud as a (height, width) structured array; a view over ``msg.data`` (never a copy)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height == 0 or width == 0:
        return np.zeros((height, width), dtype=dtype)
    if point_step <= 0:
        raise ScanError(f"PointCloud2 point_step is {point_step}; it must be positive")
    if row_step < width * point_step:
        raise ScanError(f"PointCloud2 row_step {row_step} < width {width} x point_step {point_step}")
    buf = _byte_view(msg.data)
    needed = (height - 1) * row_step + width * point_step
    if buf.size < needed:
        raise ScanError(
            f"PointCloud2 data has {buf.size} bytes, but height {height}, width {width}, "
            f"row_step {row_step} and point_step {point_step} need {needed}"
        )
    # Strided view: handles row padding (row_step > width * point_step) without copying.
    return np.ndarray((height, width), dtype=dtype, buffer=buf, offset=0, strides=(row_step, point_step))


def _native(column: np.ndarray) -> np.ndarray:
    """Column in native byte order; a copy only when bytes must be swapped."""
    if column.dtype.isnative:
        return column
    return column.astype(column.dtype.newbyteorder("="))


def _finite_mask(columns: Mapping[str, np.ndarray], leading_ndim: int) -> np.ndarray | None:
    """True where every floating-point column (every component) is finite; None if none are float."""
    mask = None
    for column in columns.values():
        if column.dtype.kind != "f":
            continue
        ok = np.isfinite(column)
        if ok.ndim > leading_ndim:
            ok = ok.all(axis=tuple(range(leading_ndim, ok.ndim)))
        mask = ok if mask is None else mask & ok
    return mask


def read_cloud(
    msg: Any,
    fields: Sequence[str] | None = None,
    skip_nans: bool = False,
    organized: bool = False,
) -> dict[str, np.ndarray]:
    """Columns of a PointCloud2 as native-endian numpy arrays, keyed by field name.

    fields: names to return (default: all, in message order); a missing one raises ScanError.
    skip_nans: drop every point where any floating-point column (of all fields in the message,
        every component) is NaN or Inf.
    organized: shape columns (height, width[, count]) instead of (height * width[, count]).
    Arrays are read-only views over ``msg.data`` where the layout allows it; copy before editing.
    """
    if skip_nans and organized:
        raise ValueError("skip_nans and organized cannot be combined: dropping points breaks the grid")
    dtype = cloud_dtype(msg)
    grid = _structured(msg, dtype)
    wanted = list(dtype.names) if fields is None else list(fields)
    for name in wanted:
        if name not in dtype.names:
            raise ScanError(f"PointCloud2 has no field {name!r} (fields: {', '.join(dtype.names) or 'none'})")
    if not organized:
        # A view when rows are unpadded; reshape copies only in the row_step-padded case.
        grid = grid.reshape(-1)
    mask = None
    if skip_nans:
        mask = _finite_mask({n: grid[n] for n in dtype.names}, grid.ndim)
        if mask is not None and mask.all():
            mask = None
    out: dict[str, np.ndarray] = {}
    for name in wanted:
        column = grid[name]
        if mask is not None:
            column = column[mask]
        out[name] = _native(column)
    return out


@dataclass
class ScanFields:
    """The fields of a LiDAR scan that the odometry uses, rows with non-finite x, y or z removed.

    xyz: (N, 3) float32, C-contiguous. intensity: (N,) float32 or None. ring: (N,) uint16 or None.
    time: (N,) float64 seconds relative to the scan stamp, or None. stamp: the scan stamp (s).
    Unpacks as ``xyz, intensity, ring, time = read_scan(msg)``.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    time: np.ndarray | None
    stamp: float

    def __iter__(self) -> Iterator[np.ndarray | None]:
        return iter((self.xyz, self.intensity, self.ring, self.time))


def _first_present(names: Sequence[str], available: Sequence[str]) -> str | None:
    return next((n for n in names if n in available), None)


# A sweep lasts ~0.1 s (10 Hz); relative per-point times are expressed in whichever unit makes
# them span roughly that. Absolute times must sit within this many seconds of the header stamp.
_SWEEP_S = 0.1
_ABSOLUTE_TOLERANCE_S = 2.0
_TICKS_PER_S = (1, 1_000, 1_000_000, 1_000_000_000)  # s, ms, µs, ns
_STATS_SAMPLE = 4096


def relative_time(values: np.ndarray, stamp_ns: int) -> np.ndarray:
    """Per-point times of any numeric type -> float64 seconds relative to the scan stamp.

    Absolute times (s, ms, µs or ns since the epoch) are recognised by lying within 2 s of the
    stamp, and closer to it than to zero; integers are converted with integer arithmetic, so
    nanosecond stamps stay exact. Otherwise the times are relative: floats no larger than 10 are
    seconds; anything else takes the unit (ms, µs, ns) that makes the sweep span closest to
    0.1 s, e.g. Ouster's uint32 ``t`` in ns. Ambiguous by nature: relative float milliseconds
    under a stamp of the same size (a simulator clock near 0.05 s) read as absolute seconds.
    """
    # The unit and the absolute/relative decision come from an evenly strided subsample: cheap
    # on 100k+ points, deterministic, and the median shrugs off a few garbage values.
    sample = values[:: max(1, values.size // _STATS_SAMPLE)].astype(np.float64)
    finite = sample[np.isfinite(sample)]
    if finite.size == 0:
        return values.astype(np.float64)
    stamp_s = stamp_ns / NS_PER_S
    middle = float(np.median(finite))
    for ticks in _TICKS_PER_S:
        approx = middle / ticks
        offset = abs(approx - stamp_s)
        if offset <= _ABSOLUTE_TOLERANCE_S and offset < 0.5 * abs(approx):
            ns_per_tick = NS_PER_S // ticks
            if values.dtype.kind in "iu":
                as_ns = values.astype(np.int64) * np.int64(ns_per_tick)
                return (as_ns - np.int64(stamp_ns)) / NS_PER_S
            # Subtract the stamp's whole ticks first (exact for floats this size), then the rest.
            whole, rest_ns = divmod(stamp_ns, ns_per_tick)
            return ((values.astype(np.float64) - whole) - rest_ns / ns_per_tick) / ticks
    largest = float(np.max(np.abs(finite)))
    if largest == 0.0 or (values.dtype.kind == "f" and largest <= 10.0):
        return values.astype(np.float64)
    ticks = min(_TICKS_PER_S[1:], key=lambda t: abs(math.log10(largest / t / _SWEEP_S)))
    # Division (not multiplication by 1e-9) keeps k ns -> k / 1e9 s correctly rounded.
    return values.astype(np.float64) / ticks


def read_scan(msg: Any, stamp: float | None = None) -> ScanFields:
    """x, y, z (+ intensity, ring, per-point time when present) of a PointCloud2 scan.

    Rows where x, y or z is NaN/Inf (as float32: a float64 coordinate beyond its range too) are
    dropped from every returned array; a NaN intensity or time stays (the point is still a point),
    so ``intensity`` and ``time`` may hold NaN. A float ring that is NaN or out of range reads 0.
    Intensity is read from ``intensity``/``reflectivity``/``i``, ring from ``ring``, time from
    ``time``/``t``/``timestamp`` (any numeric type, see :func:`relative_time`).
    stamp: the scan stamp in seconds; default the header stamp.
    Raises ScanError when x, y or z is missing or has count > 1.
    """
    names = [str(f.name) for f in msg.fields]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise ScanError(f"PointCloud2 has no {axis!r} field (fields: {', '.join(names) or 'none'})")
    intensity_name = _first_present(INTENSITY_NAMES, names)
    ring_name = _first_present(RING_NAMES, names)
    time_name = _first_present(TIME_NAMES, names)
    wanted = ["x", "y", "z"] + [n for n in (intensity_name, ring_name, time_name) if n is not None]
    cols = read_cloud(msg, fields=wanted)
    for name, column in cols.items():
        if column.ndim != 1:
            raise ScanError(f"PointCloud2 field {name!r} has count {column.shape[1]}; expected 1")
    if stamp is None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
    else:
        whole, nanosec = sec_to_stamp_parts(stamp)
        stamp_ns = whole * NS_PER_S + nanosec
    xyz = np.empty((cols["x"].shape[0], 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32's range becomes Inf, dropped below
        for i, axis in enumerate(("x", "y", "z")):
            xyz[:, i] = cols[axis]
    mask = np.isfinite(xyz).all(axis=1)  # after the cast: what the odometry would get
    if mask.all():
        mask = None

    def pick(column: np.ndarray) -> np.ndarray:
        return column if mask is None else column[mask]

    if mask is not None:
        xyz = xyz[mask]
    with np.errstate(over="ignore"):  # an intensity beyond float32's range is Inf, like a NaN one it stays
        intensity = None if intensity_name is None else pick(cols[intensity_name]).astype(np.float32)
    ring = None if ring_name is None else _ring(pick(cols[ring_name]))
    time = None if time_name is None else relative_time(pick(cols[time_name]), stamp_ns)
    return ScanFields(xyz=xyz, intensity=intensity, ring=ring, time=time, stamp=stamp_ns / NS_PER_S)


def _ring(column: np.ndarray) -> np.ndarray:
    """Ring numbers as uint16: a float ring that is not finite or outside [0, 65535] becomes 0 (no ring)."""
    if column.dtype.kind != "f":
        return column.astype(np.uint16)
    valid = np.isfinite(column) & (column >= 0) & (column <= np.iinfo(np.uint16).max)
    return np.where(valid, column, 0).astype(np.uint16)


# --------------------------------------------------------------------------- writing


def _datatype_of(name: str, dtype: np.dtype) -> int:
    datatype = _DATATYPE_OF.get((dtype.kind, dtype.itemsize))
    if datatype is None:
        raise UserError(f"cannot store column {name!r} of dtype {dtype} in a PointCloud2 (no PointField datatype)")
    return datatype


def create_cloud(
    header: Any,
    arrays: Mapping[str, np.ndarray],
    *,
    cloud_type: type,
    field_type: type,
    height: int = 1,
    is_bigendian: bool = False,
) -> Any:
    """Pack columns into a new PointCloud2 of ``cloud_type`` (rclpy or rosbags class).

    arrays: name -> (n,) or (n, count) array; the dtype picks the PointField datatype. Fields are
    packed in the given order without padding. height > 1 makes an organised cloud of
    n / height columns (rows in order). ``is_dense`` is True when every float value is finite.
    """
    if not arrays:
        raise UserError("a PointCloud2 needs at least one field")
    columns = {name: np.asarray(a) for name, a in arrays.items()}
    n = None
    layout: list[tuple[str, np.dtype, int]] = []
    for name, column in columns.items():
        if column.ndim not in (1, 2):
            raise UserError(f"column {name!r} has shape {column.shape}; expected (n,) or (n, count)")
        if n is None:
            n = column.shape[0]
        elif column.shape[0] != n:
            raise UserError(f"column {name!r} has {column.shape[0]} points, expected {n}")
        count = 1 if column.ndim == 1 else column.shape[1]
        if count < 1:
            raise UserError(f"column {name!r} has count 0")
        _datatype_of(name, column.dtype)
        base = column.dtype.newbyteorder(">" if is_bigendian else "<")
        layout.append((name, base, count))
    assert n is not None
    if height < 1 or n % height:
        raise UserError(f"{n} points do not form an organised cloud of height {height}")
    width = n // height
    dtype = np.dtype([(name, base if count == 1 else (base, (count,))) for name, base, count in layout])
    packed = np.empty(n, dtype=dtype)
    offsets = [dtype.fields[name][1] for name, _, _ in layout]
    for name, _, _ in layout:
        packed[name] = columns[name]
    is_dense = all(bool(np.isfinite(c).all()) for c in columns.values() if c.dtype.kind == "f")
    fields = [
        field_type(name=name, offset=offset, datatype=_datatype_of(name, base), count=count)
        for (name, base, count), offset in zip(layout, offsets)
    ]
    raw = packed.view(np.uint8).reshape(-1)
    if dataclasses.is_dataclass(cloud_type):  # rosbags typestore class: data is an np.uint8 array
        data: Any = raw
    else:  # rclpy: array.array skips the per-byte validation that bytes or lists trigger
        data = array.array("B")
        data.frombytes(raw)
    return cloud_type(
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bool(is_bigendian),
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * width,
        data=data,
        is_dense=is_dense,
    )
