"""ROS recordings in and out: sensor_msgs/PointCloud2 messages of a ROS 1 `.bag`, a ROS 2 `.db3` (SQLite) or
`.mcap` recording -> RecordedCloud (points (H, W, 3) or (N, 3) float32, metres, NaN = missing); labelled
clouds -> a ROS 2 MCAP file. Reading and writing go through the `rosbags` library, so no ROS install is needed.

    for cloud in read_clouds("cell7.bag", "/camera/points"):
        labels = segmenter(cloud.points)            # binseg.segment.Segmenter

A PointCloud2 is decoded with one numpy structured dtype built from its fields (name, offset, datatype,
count), point_step, row_step and is_bigendian: no loop over points. x, y and z may be float32 or float64;
other fields (rgb, intensity, ...) are not read, and are kept byte for byte in what write_labelled_bag writes.
"""

from __future__ import annotations

import os
import secrets
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Iterator

import numpy as np

from binseg._checks import InputError
from binseg.types import WORKPIECE, finite_rows

__all__ = ["RECORDING_SUFFIXES", "POINTCLOUD2", "MAX_POINTS", "LABEL_FIELD", "WORKPIECE_TOPIC_SUFFIX", "SUMMARY_FILE",
           "RecordedMessage", "RecordedCloud", "is_recording", "check_recording", "recording_topics",
           "read_messages", "placement_transform", "message_to_cloud", "read_clouds", "pointcloud2_to_points", "LabelledBagWriter"]

RECORDING_SUFFIXES = (".bag", ".db3", ".mcap")
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: Ten times the 5 million points of today's largest bin-picking sensors: a message claiming more is damaged,
#: and is refused before anything of its size is allocated.
MAX_POINTS = 50_000_000
#: The uint8 field (0 background, 1 workpiece) that write adds to each cloud.
LABEL_FIELD = "label"
#: The topic of the workpiece-only clouds in a written bag: <topic>/workpiece.
WORKPIECE_TOPIC_SUFFIX = "/workpiece"
#: What `binseg segment RECORDING` writes beside the messages' folders.
SUMMARY_FILE = "summary.json"

#: sensor_msgs/PointField datatype -> numpy type code (without byte order).
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_DATATYPE_NAMES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32", 7: "FLOAT32",
                   8: "FLOAT64"}
_UINT8 = 2
_KINDS = {".bag": "a ROS 1 bag", ".db3": "a ROS 2 SQLite bag", ".mcap": "an MCAP file", "dir": "a ROS 2 bag folder"}
_REPAIR = {".bag": "`rosbag reindex` repairs a ROS 1 bag whose recording was cut off",
           ".mcap": "`mcap recover` repairs a cut-off MCAP file",
           ".db3": "`sqlite3 FILE .recover` salvages a damaged SQLite file",
           "dir": "`ros2 bag reindex` rebuilds a damaged metadata.yaml"}


@dataclass(frozen=True, eq=False)
class RecordedMessage:
    """One PointCloud2 message of a recording, as read.

    index : its position on the topic, from 0. log_time_ns : when the recorder received it (ns since the epoch).
    stamp_ns : its header stamp (ns since the epoch). message : the deserialized sensor_msgs/PointCloud2.
    """

    index: int
    topic: str
    log_time_ns: int
    stamp_ns: int
    frame_id: str
    message: object

    @property
    def stamp(self) -> tuple[int, int]:
        """The header stamp as ROS writes it: (sec, nanosec)."""
        return divmod(self.stamp_ns, 1_000_000_000)

    @property
    def name(self) -> str:
        """index_sec.nanosec, e.g. 000003_1700000000.250000000: the message's output folder."""
        sec, nanosec = self.stamp
        return f"{self.index:06d}_{sec}.{nanosec:09d}"

    def to_json(self) -> dict:
        sec, nanosec = self.stamp
        return {"index": self.index, "folder": self.name, "stamp": {"sec": sec, "nanosec": nanosec},
                "stamp_ns": self.stamp_ns, "log_time_ns": self.log_time_ns, "frame_id": self.frame_id}


@dataclass(frozen=True, eq=False)
class RecordedCloud(RecordedMessage):
    """A RecordedMessage with its points: (H, W, 3) for an organized cloud (height > 1), else (N, 3); float32,
    metres, after units and extrinsics; NaN rows are missing points (NaN or inf in the message, and all-zero
    points of an organized cloud, as binseg.io.read_cloud treats them)."""

    points: np.ndarray


# --- recognising and opening a recording ------------------------------------------------------------------

def is_recording(path: str | os.PathLike) -> bool:
    """Whether path names a ROS recording: a .bag, .db3 or .mcap file, or a folder with a metadata.yaml."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in RECORDING_SUFFIXES


def _require_rosbags() -> None:
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise InputError("reading and writing ROS recordings needs the rosbags library: pip install binseg[io]") from None


def check_recording(path: str | os.PathLike) -> Path:
    """The path of a readable-looking recording, or FileNotFoundError / InputError saying what is wrong."""
    _require_rosbags()
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path
        inside = sorted(p.name for p in path.iterdir() if p.suffix.lower() in (".db3", ".mcap"))
        hint = (f"give the storage file inside it ({', '.join(inside)})" if inside else
                "give a ROS 1 .bag, a ROS 2 .db3 or .mcap file, or a ROS 2 bag folder")
        raise InputError(f"recording folder {path} has no metadata.yaml, so it is not a ROS 2 bag folder; {hint}")
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise InputError(f"unknown recording type {path.suffix or '(none)'} for {path}; give a ROS 1 .bag, a ROS 2 "
                         ".db3 or .mcap file, or a ROS 2 bag folder (with metadata.yaml)")
    if path.stat().st_size == 0:
        raise InputError(f"recording {path} is an empty file; copy the recording again")
    return path


def _kind(path: Path) -> str:
    return "dir" if path.is_dir() else path.suffix.lower()


def _read_errors() -> tuple[type[BaseException], ...]:
    """What rosbags and the storage libraries under it raise on a damaged recording."""
    import apsw
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errors = [AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, TypesysError, apsw.Error,
              struct.error, EOFError, ValueError, IndexError, KeyError, TypeError,
              RuntimeError]  # lz4 raises RuntimeError on a damaged compressed chunk
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd
    errors.append(zstd.ZstdError)
    return tuple(errors)


def _damaged(path: Path, error: BaseException, where: str = "") -> InputError:
    kind = _kind(path)
    detail = " ".join(str(error).split()) or type(error).__name__
    return InputError(f"could not read recording {path}{where}: it is truncated, damaged or not {_KINDS[kind]} "
                      f"({detail}); copy it again, or repair it ({_REPAIR[kind]})")


class _Reader:
    """rosbags' AnyReader on one recording, with every failure turned into InputError naming the file."""

    def __init__(self, path: Path):
        self.path = path
        self.errors = _read_errors()

    def __enter__(self):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            # Recordings made before rosbag2 stored message definitions need a typestore to decode; the
            # PointCloud2 and Header definitions are the same in every ROS 2 distribution.
            self.reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except (FileNotFoundError, PermissionError):
            raise
        except self.errors + (OSError,) as error:
            raise _damaged(self.path, error) from None
        return self.reader

    def __exit__(self, *exc_info):
        try:
            self.reader.close()
        except self.errors:
            pass
        return False


def _topic_lines(reader) -> str:
    topics = reader.topics
    if not topics:
        return "it holds no topics"
    return "its topics: " + ", ".join(
        f"{name} ({info.msgtype or 'several types'}, {info.msgcount} message{'' if info.msgcount == 1 else 's'})"
        for name, info in topics.items())


def _pick_topic(reader, path: Path, topic: str | None) -> str:
    """The topic to read: the one given (a missing leading slash forgiven), else the only PointCloud2 topic."""
    topics = reader.topics
    clouds = [name for name, info in topics.items() if info.msgtype == POINTCLOUD2]
    if topic is None:
        if len(clouds) == 1:
            return clouds[0]
        if not clouds:
            raise InputError(f"recording {path} has no {POINTCLOUD2} topic; {_topic_lines(reader)}")
        raise InputError(f"recording {path} has {len(clouds)} {POINTCLOUD2} topics ({', '.join(clouds)}); "
                         "choose one with --topic")
    if topic not in topics and "/" + topic.lstrip("/") in topics:
        topic = "/" + topic.lstrip("/")
    if topic not in topics:
        raise InputError(f"recording {path} has no topic {topic!r}; {_topic_lines(reader)}; give one with --topic")
    types = sorted({connection.msgtype for connection in topics[topic].connections})
    if types != [POINTCLOUD2]:
        others = f"its {POINTCLOUD2} topics: {', '.join(clouds)}" if clouds else \
            f"it has no {POINTCLOUD2} topic; {_topic_lines(reader)}"
        raise InputError(f"topic {topic} of recording {path} carries {', '.join(types)}, not {POINTCLOUD2}; {others}")
    if topics[topic].msgcount == 0:
        raise InputError(f"topic {topic} of recording {path} holds no messages; {_topic_lines(reader)}")
    return topic


def recording_topics(path: str | os.PathLike) -> dict[str, str]:
    """Topic -> message type of a recording (None where a topic carries several types)."""
    path = check_recording(path)
    with _Reader(path) as reader:
        return {name: info.msgtype for name, info in reader.topics.items()}


def read_messages(path: str | os.PathLike, topic: str | None = None) -> Iterator[RecordedMessage]:
    """The PointCloud2 messages of one topic, in recording order.

    topic : e.g. "/camera/points"; None = the recording's only PointCloud2 topic.
    Raises InputError for a missing topic or one of another type (naming the topics there are), and for a
    truncated or damaged recording (also when the damage is found part-way through).
    """
    path = check_recording(path)
    opened = _Reader(path)
    with opened as reader:
        topic = _pick_topic(reader, path, topic)
        connections = [c for c in reader.connections if c.topic == topic]
        stream = reader.messages(connections=connections)
        index = 0
        while True:
            try:
                item = next(stream, None)
                if item is None:
                    return
                connection, log_time, raw = item
                message = reader.deserialize(raw, connection.msgtype)
                stamp = message.header.stamp
                stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
                frame_id = str(message.header.frame_id)
            except (FileNotFoundError, PermissionError):
                raise
            except opened.errors + (OSError, AttributeError) as error:
                raise _damaged(path, error, f" at message {index} of {topic}") from None
            yield RecordedMessage(index, topic, int(log_time), stamp_ns, frame_id, message)
            index += 1


# --- PointCloud2 -> points ----------------------------------------------------------------------------------

def _message_bytes(data) -> np.ndarray:
    """The message's data as a flat uint8 array, without a copy (rosbags gives an ndarray, rclpy an
    array.array, rospy bytes)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, (list, tuple)):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def _layout(message, name: str) -> tuple[int, int, int, int, np.ndarray]:
    """(height, width, point_step, row_step, data) after checking that the data holds what they claim."""
    height, width, point_step, row_step = (int(getattr(message, key)) for key in
                                           ("height", "width", "point_step", "row_step"))
    if min(height, width, point_step, row_step) < 0:
        raise InputError(f"{name} must have non-negative height, width, point_step and row_step, got {height}, "
                         f"{width}, {point_step}, {row_step}; the message is damaged")
    num_points = height * width
    if num_points == 0:
        raise InputError(f"{name} holds no points (width {width}, height {height})")
    if num_points > MAX_POINTS:
        raise InputError(f"{name} claims {width} x {height} = {num_points:,} points, more than the {MAX_POINTS:,} "
                         "binseg reads; the message is damaged or not a sensor scan")
    if point_step == 0:
        raise InputError(f"{name} must have a point_step of at least 1 byte, got 0; the message is damaged")
    if height > 1 and row_step < width * point_step:
        raise InputError(f"{name} must have a row_step of at least width x point_step = {width} x {point_step} = "
                         f"{width * point_step} bytes, got {row_step}; the message is damaged")
    row_step = max(row_step, width * point_step) if height == 1 else row_step
    data = _message_bytes(message.data)
    needed = (height - 1) * row_step + width * point_step
    if data.size < needed:
        raise InputError(f"{name} claims {width} x {height} points of {point_step} bytes ({needed:,} bytes of data) "
                         f"but carries {data.size:,} bytes; the message is truncated or damaged")
    return height, width, point_step, row_step, data


def _xyz_dtype(message, point_step: int, name: str) -> np.dtype:
    """A structured dtype of itemsize point_step that reads x, y and z where the fields say they are."""
    fields = {}
    for field in message.fields:
        fields.setdefault(str(field.name), field)
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise InputError(f"{name} must have fields x, y and z, got {', '.join(fields) or 'no fields'}; give a topic "
                         "of 3-D points (a depth image topic is not a cloud)")
    order = ">" if bool(message.is_bigendian) else "<"
    formats, offsets = [], []
    for axis in "xyz":
        field = fields[axis]
        datatype, offset, count = int(field.datatype), int(field.offset), int(field.count)
        code = _DATATYPES.get(datatype)
        if code not in ("f4", "f8"):
            raise InputError(f"{name}: field {axis} must be FLOAT32 or FLOAT64 (PointField datatype 7 or 8), got "
                             f"{_DATATYPE_NAMES.get(datatype, 'unknown')} ({datatype})")
        if count != 1:
            raise InputError(f"{name}: field {axis} must hold one value per point (count 1), got count {count}")
        size = np.dtype(code).itemsize
        if offset < 0 or offset + size > point_step:
            raise InputError(f"{name}: field {axis} ({size} bytes at offset {offset}) must lie inside the point_step "
                             f"of {point_step} bytes; the message is damaged")
        formats.append(order + code)
        offsets.append(offset)
    return np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets, "itemsize": point_step})


def pointcloud2_to_points(message, *, name: str = "PointCloud2 message") -> np.ndarray:
    """Points of a sensor_msgs/PointCloud2 (from rosbags, rclpy or rospy): (H, W, 3) when height > 1
    (organized), else (N, 3); float32, in the message's frame and units; NaN where a coordinate is NaN or inf.

    Float64 coordinates become float32 (0.1 mm steps at 1 km from the origin, ample for a robot cell).

    Examples
    --------
    >>> from types import SimpleNamespace as Msg
    >>> fields = [Msg(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    >>> data = np.array([[1, 2, 3], [4, 5, np.inf]], "<f4").tobytes()
    >>> pointcloud2_to_points(Msg(height=1, width=2, fields=fields, is_bigendian=False, point_step=12,
    ...                           row_step=24, data=data))
    array([[ 1.,  2.,  3.],
           [nan, nan, nan]], dtype=float32)
    """
    height, width, point_step, row_step, data = _layout(message, name)
    dtype = _xyz_dtype(message, point_step, name)
    records = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))
    points = np.empty((height, width, 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # a float64 beyond float32's range becomes inf, then NaN
        for column, axis in enumerate("xyz"):
            points[..., column] = records[axis]
    flat = points.reshape(-1, 3)
    flat[~finite_rows(flat)] = np.nan
    return points if height > 1 else points[0]


def placement_transform(*, extrinsics=None, frame: str = "world") -> np.ndarray | None:
    """The 4x4 transform that brings a recording's points z up, checked once: the extrinsics (T_world_from_cam,
    an array or a file path), or the camera-looking-down flip for frame="camera" (and "level", which is then
    levelled on the points: camera.level_transform), or None ("world" / "auto")."""
    from binseg.io.camera import check_transform, read_extrinsics
    from binseg.io.clouds import FRAMES, T_UP_FROM_CAM

    if frame not in FRAMES:
        raise InputError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    if extrinsics is None:
        return T_UP_FROM_CAM if frame in ("camera", "level") else None  # "level": levelled on the points after
    if frame in ("camera", "level"):
        raise InputError(f"give either --extrinsics (camera-to-world) or --frame {frame}, not both")
    if not isinstance(extrinsics, np.ndarray):
        return read_extrinsics(extrinsics)
    return check_transform(extrinsics, "extrinsics")


def message_to_cloud(recorded: RecordedMessage, *, units: str = "m", extrinsics=None,
                     frame: str = "world") -> RecordedCloud:
    """Decode a RecordedMessage and bring its points into binseg's z-up frame, as binseg.io.read_cloud does
    for a file: units scale, all-zero points of an organized cloud become missing, then the transform.

    extrinsics : 4x4 camera-to-world T_world_from_cam (or a file path); frame : "world" / "auto" (as given)
    or "camera" (a camera-frame cloud looking down: distance becomes height), or "level" (as "camera", then
    turned so that the largest plane facing up is level). See placement_transform.
    """
    from binseg.io.clouds import _unit_scale

    scale = _unit_scale(units)
    transform = placement_transform(extrinsics=extrinsics, frame=frame)
    name = f"message {recorded.index} of {recorded.topic}"
    points = pointcloud2_to_points(recorded.message, name=name)
    shape = points.shape
    flat = points.reshape(-1, 3)
    if scale != 1:
        flat = flat * np.float32(scale)
    if len(shape) == 3:  # organized sensor clouds mark missing returns with NaN or with all-zero points
        flat[(flat == 0).all(axis=1)] = np.nan
    if not finite_rows(flat).any():
        raise InputError(f"{name} has no valid points: all {len(flat)} are NaN, inf or zero; a frame without returns?")
    if transform is not None:
        flat = (flat.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
    if frame == "level" and extrinsics is None:
        from binseg.io.camera import level_transform

        rotation = level_transform(flat)[:3, :3]
        flat = (flat.astype(np.float64) @ rotation.T).astype(np.float32)
    fields = {key: getattr(recorded, key) for key in ("index", "topic", "log_time_ns", "stamp_ns", "frame_id",
                                                      "message")}
    return RecordedCloud(**fields, points=flat.reshape(shape))


def read_clouds(path: str | os.PathLike, topic: str | None = None, *, units: str = "m", extrinsics=None,
                frame: str = "world") -> Iterator[RecordedCloud]:
    """The clouds of one PointCloud2 topic of a ROS 1 .bag, ROS 2 .db3 / .mcap file or ROS 2 bag folder.

    topic : None = the recording's only PointCloud2 topic. units, extrinsics, frame : as message_to_cloud.
    Yields RecordedCloud (index, topic, stamp_ns, log_time_ns, frame_id, points, message) in recording order;
    raises InputError at the first message that cannot be read or decoded.
    """
    transform = placement_transform(extrinsics=extrinsics, frame=frame)  # read and checked once
    to_level = frame == "level" and extrinsics is None
    for recorded in read_messages(path, topic):
        if to_level:
            transform = first_cloud_levelling(message_to_cloud(recorded, units=units, extrinsics=transform).points,
                                              transform, frame)
            to_level = False
        yield message_to_cloud(recorded, units=units, extrinsics=transform)


def first_cloud_levelling(points: np.ndarray, transform, frame: str):
    """The transform that levels a recording's clouds, found once on its first cloud (a cell's camera stays put,
    and each search costs tens of ms), or None to keep `transform`. points : the first cloud as `transform` placed
    it. frame "level": levelled (camera.level_transform) on top of the flip; "auto": the same, from the camera's own
    frame, when the cloud is in it (camera.is_camera_frame: organized, or on its pixel rays); else None."""
    from binseg.io.camera import camera_frame_levelling, level_transform

    if frame == "level":
        return level_transform(points) @ transform
    if frame == "auto" and transform is None:
        return camera_frame_levelling(points)
    return None


# --- labelled clouds -> a ROS 2 MCAP file ---------------------------------------------------------------------

def _point_bytes(message) -> tuple[np.ndarray, list]:
    """(H * W, point_step) uint8 view of the message's points (row padding skipped), and its fields."""
    height, width, point_step, row_step, data = _layout(message, "PointCloud2 message")
    rows = np.ndarray((height, width, point_step), dtype=np.uint8, buffer=data, strides=(row_step, point_step, 1))
    return rows.reshape(height * width, point_step), list(message.fields)


class LabelledBagWriter:
    """Write labelled clouds to a ROS 2 MCAP file: each cloud again on its topic with a uint8 `label` field added
    (0 background, 1 workpiece; the other fields byte for byte), and its workpiece points alone on
    <topic>/workpiece; header stamps, frame ids and receive times kept.

    Atomic: the bag is written into a hidden folder beside path and renamed into place by close(); an error
    (or abort()) leaves neither a half bag nor the temporary folder.

        with LabelledBagWriter("labelled.mcap") as bag:
            for cloud in read_clouds("cell7.bag"):
                bag.write(cloud, segmenter(cloud.points))
    """

    def __init__(self, path: str | os.PathLike, *, metadata: dict[str, str] | None = None):
        path = Path(path)
        if path.suffix.lower() != ".mcap":
            raise InputError(f"--write-bag must name a .mcap file (a ROS 2 MCAP recording), got {path}; e.g. "
                             f"{path.with_suffix('.mcap').name}")
        if path.is_dir():
            raise InputError(f"--write-bag {path} is a folder; give the path of a .mcap file to write")
        _require_rosbags()
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.metadata = dict(metadata or {})
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)  # what a ROS 2 tool reads; PointCloud2 is alike in all
        self._writer = None
        self._temp: Path | None = None
        self._connections: dict[str, object] = {}
        self._is_aborted = False
        self.num_messages = 0

    def __enter__(self) -> "LabelledBagWriter":
        return self

    def __exit__(self, exc_type, exc, traceback) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def _open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._temp = self.path.parent / f".{self.path.name}.{secrets.token_hex(6)}.tmp"
        self._writer = Writer(self._temp, version=9, storage_plugin=StoragePlugin.MCAP)
        for key, value in self.metadata.items():
            self._writer.set_custom_data(key, str(value))
        self._writer.open()

    def _connection(self, topic: str):
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, POINTCLOUD2, typestore=self._typestore)
        return self._connections[topic]

    def _cloud(self, source, fields, height: int, width: int, point_step: int, data: np.ndarray, is_dense: bool):
        types = self._typestore.types
        stamp = source.header.stamp
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=int(stamp.sec), nanosec=int(stamp.nanosec)),
            frame_id=str(source.header.frame_id))
        point_field = types["sensor_msgs/msg/PointField"]
        return types[POINTCLOUD2](
            header=header, height=height, width=width,
            fields=[point_field(name=str(f.name), offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
                    for f in fields],
            is_bigendian=bool(source.is_bigendian), point_step=point_step, row_step=width * point_step,
            data=np.ascontiguousarray(data).reshape(-1), is_dense=is_dense)

    def write(self, cloud: RecordedMessage, labels: np.ndarray) -> None:
        """Write one cloud with its labels ((H, W) or (N,) uint8, as Segmenter returns them for cloud.points)."""
        message = cloud.message
        points, fields = _point_bytes(message)
        labels = np.asarray(labels)
        if labels.size != len(points):
            raise InputError(f"labels must have one value per point of message {cloud.index} ({len(points)}), got "
                             f"shape {labels.shape}")
        labels = labels.reshape(-1).astype(np.uint8, copy=False)
        point_step = points.shape[1]
        # The label goes after the existing bytes; the step is rounded up to 4 bytes, as PCL pads its points.
        labelled_step = (point_step + 1 + 3) // 4 * 4
        labelled = np.zeros((len(points), labelled_step), dtype=np.uint8)
        labelled[:, :point_step] = points
        labelled[:, point_step] = labels
        kept = [f for f in fields if str(f.name) != LABEL_FIELD]  # a label field already there is replaced
        label_field = SimpleNamespace(name=LABEL_FIELD, offset=point_step, datatype=_UINT8, count=1)
        height, width = int(message.height), int(message.width)
        outputs = [
            (cloud.topic, self._cloud(message, kept + [label_field], height, width, labelled_step, labelled,
                                      bool(message.is_dense))),
        ]
        workpiece = points[labels == WORKPIECE]
        # Missing points are always background, so every workpiece point is finite: a dense cloud.
        outputs.append((cloud.topic + WORKPIECE_TOPIC_SUFFIX,
                        self._cloud(message, fields, 1, len(workpiece), point_step, workpiece, True)))
        if self._is_aborted:
            raise InputError(f"the bag {self.path} was aborted after an error; start a new LabelledBagWriter")
        try:
            if self._writer is None:
                self._open()
            for topic, out in outputs:
                data = self._typestore.serialize_cdr(out, POINTCLOUD2)
                self._writer.write(self._connection(topic), cloud.log_time_ns, data)
        except BaseException as error:
            self.abort()
            raise self._disk_full(error) or error
        self.num_messages += 1

    def close(self) -> Path | None:
        """Finish the bag and move it to its path; returns the path (None when nothing was written)."""
        if self._writer is None:
            return None
        try:
            self._writer.close()
            self._writer = None
            storage = self._temp / f"{self._temp.name}.mcap"
            with open(storage, "rb") as file:
                os.fsync(file.fileno())
            os.replace(storage, self.path)
        except BaseException as error:
            self.abort()
            raise self._disk_full(error) or error
        shutil.rmtree(self._temp, ignore_errors=True)
        self._temp = None
        return self.path

    def abort(self) -> None:
        """Drop what was written so far; nothing is left on disk."""
        self._is_aborted = True
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()
            except Exception:  # the storage may already be broken (disk full); the folder goes anyway
                pass
        if self._temp is not None:
            shutil.rmtree(self._temp, ignore_errors=True)
            self._temp = None

    def _disk_full(self, error: BaseException):
        from binseg.io.atomic import DISK_FULL_ERRNOS, DiskFullError

        if isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS:
            return DiskFullError(f"no space left on the disk of {self.path.parent} while writing {self.path.name}; "
                                 "free some space or choose another --write-bag, then run again (nothing "
                                 "half-written was left)")
        return None
