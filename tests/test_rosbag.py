"""ROS recordings in and out (binseg.io.rosbag, `binseg segment RECORDING`): small recordings written with rosbags
itself (ROS 1 .bag, ROS 2 .db3 folder and file, .mcap; organized and unorganized clouds; float32 and float64;
rgb, intensity and ring fields, row padding, big-endian) must give the labels that segmenting the same points
from a .npy file gives, and the hand truth of tests/height_rule.py; the labelled MCAP keeps every input byte,
stamp and frame id; bad recordings and lying messages are refused in one line."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("rosbags")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag1 import Writer as Ros1Writer  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Ros2Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from binseg._checks import InputError  # noqa: E402
from binseg.cli import main  # noqa: E402
from binseg.io.rosbag import (MAX_POINTS, LabelledBagWriter, pointcloud2_to_points, read_clouds,  # noqa: E402
                              read_messages)
from binseg.segment import Segmenter  # noqa: E402
from binseg.types import BACKGROUND, WORKPIECE  # noqa: E402
from height_rule import box_scene, save_height_rule_checkpoint  # noqa: E402

TOPIC = "/camera/points"
CLOUD = "sensor_msgs/msg/PointCloud2"
STAMPS = ((1_700_000_000, 250_000_000), (1_700_000_001, 5))
ROWS, COLS = 41, 51  # box_scene lays its points out row by row: an organized cloud
ROS1, ROS2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)
#: T_world_from_cam: a camera 0.6 m above the floor looking down (x kept, y and z flipped), shifted in x and y.
T_WORLD_FROM_CAM = np.array([[1.0, 0, 0, 0.05], [0, -1, 0, 0.02], [0, 0, -1, 0.6], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def rule_model(tmp_path_factory):
    return save_height_rule_checkpoint(tmp_path_factory.mktemp("rule") / "rule.pt")


@pytest.fixture(scope="module")
def boxes():
    return box_scene(origin=(0.3, -0.1))  # off the origin, so no real point is all zeros


def scans(boxes, organized: bool):
    """Two scans and their hand truth: the box scene, then the same with every 7th point missing (NaN) and, in an
    organized cloud, every 11th too (all zeros, as some sensors mark no return); unorganized ones shuffled."""
    order = np.arange(boxes.num_points) if organized else np.random.default_rng(3).permutation(boxes.num_points)
    points, truth = boxes.points[order].astype(np.float64), boxes.labels[order]
    holed, holed_truth = points.copy(), truth.copy()
    holed[::7], holed_truth[::7] = np.nan, BACKGROUND
    if organized:
        holed[1::11], holed_truth[1::11] = 0.0, BACKGROUND
    result = [(points, truth), (holed, holed_truth)]
    if organized:
        result = [(p.reshape(ROWS, COLS, 3), t.reshape(ROWS, COLS)) for p, t in result]
    return result


def to_camera(points):
    """World points -> the camera frame of T_WORLD_FROM_CAM; an all-zero point (no return) stays all zeros."""
    cam_from_world = np.linalg.inv(T_WORLD_FROM_CAM)
    moved = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    moved[(points == 0).all(axis=-1)] = 0.0
    return moved


#: Point layouts: (x/y/z type, extra fields, row padding in bytes, big-endian).
PLAIN_F32 = ("f4", False, 0, False)
PLAIN_F64 = ("f8", False, 0, False)
#: intensity before x, a packed rgb and a ring number after z, 8 bytes of row padding, big-endian.
WITH_EXTRAS = ("f4", True, 8, True)


def layout_dtype(xyz: str, extras: bool, bigendian: bool) -> np.dtype:
    order = ">" if bigendian else "<"
    if not extras:
        size = np.dtype(xyz).itemsize
        return np.dtype({"names": ["x", "y", "z"], "formats": [order + xyz] * 3, "offsets": [0, size, 2 * size],
                         "itemsize": 3 * size + 4})  # 4 bytes of padding per point, as drivers often leave
    return np.dtype({"names": ["intensity", "x", "y", "z", "rgb", "ring"],
                     "formats": [order + "f4", order + xyz, order + xyz, order + xyz, order + "u4", order + "u2"],
                     "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})


def extras_of(num_points: int) -> dict:
    rng = np.random.default_rng(num_points)
    return {"intensity": rng.uniform(0, 4000, num_points).astype(np.float32),
            "rgb": rng.integers(0, 2**24, num_points).astype(np.uint32),
            "ring": rng.integers(0, 64, num_points).astype(np.uint16)}


def cloud_message(typestore, points, layout=PLAIN_F32, *, stamp=STAMPS[0], frame_id="camera_optical",
                  width=None):
    """A PointCloud2 of points ((H, W, 3) organized or (N, 3)), laid out by hand with a structured dtype."""
    xyz, extras, padding, bigendian = layout
    grid = points if points.ndim == 3 else points[None]
    height, true_width = grid.shape[:2]
    dtype = layout_dtype(xyz, extras, bigendian)
    records = np.zeros((height, true_width), dtype)
    for column, axis in enumerate("xyz"):
        records[axis] = grid[..., column]
    if extras:
        for name, values in extras_of(height * true_width).items():
            records[name] = values.reshape(height, true_width)
    row_step = true_width * dtype.itemsize + padding
    data = np.full((height, row_step), 0xAB, np.uint8)  # padding bytes that are not zero
    data[:, :true_width * dtype.itemsize] = records.view(np.uint8).reshape(height, -1)
    datatypes = {"f4": 7, "f8": 8, "u4": 6, "u2": 4}
    field = typestore.types["sensor_msgs/msg/PointField"]
    fields = [field(name=name, offset=dtype.fields[name][1], datatype=datatypes[dtype.fields[name][0].str[1:]],
                    count=1) for name in dtype.names]
    header = typestore.types["std_msgs/msg/Header"]
    time = typestore.types["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1])
    header = header(seq=0, stamp=time, frame_id=frame_id) if typestore is ROS1 else header(stamp=time,
                                                                                          frame_id=frame_id)
    return typestore.types[CLOUD](header=header, height=height, width=width or true_width, fields=fields,
                                  is_bigendian=bigendian, point_step=dtype.itemsize, row_step=row_step,
                                  data=data.reshape(-1), is_dense=False)


def image_message(typestore):
    header = typestore.types["std_msgs/msg/Header"]
    time = typestore.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    header = header(seq=0, stamp=time, frame_id="cam") if typestore is ROS1 else header(stamp=time, frame_id="cam")
    return typestore.types["sensor_msgs/msg/Image"](header=header, height=2, width=2, encoding="mono8",
                                                    is_bigendian=0, step=2, data=np.zeros(4, np.uint8))


def write_recording(folder, kind: str, messages) -> "Path":
    """messages: [(topic, msgtype, make(typestore) -> message, log_time_ns)] -> the recording's path.
    kind: bag (ROS 1), db3-folder, db3 (the .db3 file of a ROS 2 folder), mcap (the .mcap file)."""
    folder.mkdir(parents=True, exist_ok=True)
    if kind == "bag":
        with Ros1Writer(folder / "rec.bag") as writer:
            connections = {}
            for topic, msgtype, make, log_time in messages:
                if topic not in connections:
                    connections[topic] = writer.add_connection(topic, msgtype, typestore=ROS1)
                writer.write(connections[topic], log_time, ROS1.serialize_ros1(make(ROS1), msgtype))
        return folder / "rec.bag"
    plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
    with Ros2Writer(folder / "rec", version=9, storage_plugin=plugin) as writer:
        connections = {}
        for topic, msgtype, make, log_time in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ROS2)
            writer.write(connections[topic], log_time, ROS2.serialize_cdr(make(ROS2), msgtype))
    return {"db3-folder": folder / "rec", "db3": folder / "rec" / "rec.db3", "mcap": folder / "rec" / "rec.mcap"}[kind]


def cloud_messages(scan_list, layout):
    return [(TOPIC, CLOUD, lambda ts, p=points, s=stamp: cloud_message(ts, p, layout, stamp=s), 10**9 * (i + 1))
            for i, ((points, _), stamp) in enumerate(zip(scan_list, STAMPS))]


def folder_name(index: int) -> str:
    return f"{index:06d}_{STAMPS[index][0]}.{STAMPS[index][1]:09d}"


# --- a recording segments as the same points from files do -------------------------------------------------

@pytest.mark.parametrize("kind, organized, layout, in_camera_frame", [
    ("bag", True, PLAIN_F32, False),
    ("db3-folder", False, PLAIN_F64, False),
    ("mcap", True, WITH_EXTRAS, False),
    ("db3", False, WITH_EXTRAS, True),   # camera-frame points with --extrinsics and --roi
])
def test_labels_equal_those_of_the_same_points_from_npy_files(tmp_path, rule_model, boxes, kind, organized,
                                                              layout, in_camera_frame):
    scan_list = scans(boxes, organized)
    options = []
    if in_camera_frame:
        (tmp_path / "T.json").write_text(json.dumps(T_WORLD_FROM_CAM.tolist()))
        options = ["--extrinsics", str(tmp_path / "T.json"), "--roi", "0.3", "0.36", "-0.1", "-0.02"]
        scan_list = [(to_camera(p), t) for p, t in scan_list]
    recording = write_recording(tmp_path / "rec", kind, cloud_messages(scan_list, layout))
    out = tmp_path / "out"
    assert main(["segment", str(recording), "--topic", TOPIC, "--model", str(rule_model), "--out", str(out),
                 *options]) == 0
    (tmp_path / "npy").mkdir()
    for index, (points, _) in enumerate(scan_list):
        np.save(tmp_path / "npy" / f"{folder_name(index)}.npy", points.astype(np.float32))
    assert main(["segment", str(tmp_path / "npy" / "*.npy"), "--model", str(rule_model), "--out",
                 str(tmp_path / "from_npy"), *options]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["topic"] == TOPIC and summary["num_messages"] == 2 and summary["num_failed"] == 0
    for index, (points, truth) in enumerate(scan_list):
        labels = np.load(out / folder_name(index) / "labels.npy")
        assert labels.shape == points.shape[:-1]  # organized clouds keep their (H, W) shape
        assert np.array_equal(labels, np.load(tmp_path / "from_npy" / folder_name(index) / "labels.npy"))
        if in_camera_frame:  # the roi keeps x <= 0.36 - 0.05 (T's shift) and y inside: the large box only
            world = points.reshape(-1, 3) @ T_WORLD_FROM_CAM[:3, :3].T + T_WORLD_FROM_CAM[:3, 3]
            inside = (world[:, 0] <= 0.36 + 0.001) & (world[:, 1] >= -0.1 - 0.001) & (world[:, 1] <= -0.02 + 0.001)
            truth = np.where(inside, truth.reshape(-1), BACKGROUND).reshape(truth.shape)
        assert np.array_equal(labels, truth)
        entry = summary["messages"][index]
        assert entry["folder"] == folder_name(index) and entry["frame_id"] == "camera_optical"
        assert entry["stamp"] == {"sec": STAMPS[index][0], "nanosec": STAMPS[index][1]}
        assert entry["log_time_ns"] == 10**9 * (index + 1)
        flat = points.reshape(-1, 3)
        is_missing = np.isnan(flat).any(axis=1) | ((flat == 0).all(axis=1) if organized else False)
        assert entry["counts"]["missing_points"] == int(is_missing.sum()) and (index == 0) == (not is_missing.any())
        assert {"load", "network", "write", "total"} <= set(entry["timings_ms"])
        assert (out / folder_name(index) / "report.json").is_file()
    assert set(summary["timings_ms"]) == {"total"}


def test_read_clouds_gives_arrays_for_a_segmenter(tmp_path, rule_model, boxes):
    organized, unorganized = scans(boxes, True), scans(boxes, False)
    messages = cloud_messages(organized, PLAIN_F64)
    messages.append(("/lidar/points", CLOUD, lambda ts: cloud_message(ts, unorganized[0][0], WITH_EXTRAS), 5))
    recording = write_recording(tmp_path, "mcap", messages)
    segmenter = Segmenter.load(rule_model)
    clouds = list(read_clouds(recording, TOPIC))
    assert [c.index for c in clouds] == [0, 1] and [c.stamp for c in clouds] == list(STAMPS)
    for cloud, (points, truth) in zip(clouds, organized):
        assert cloud.points.shape == (ROWS, COLS, 3) and cloud.points.dtype == np.float32
        assert cloud.frame_id == "camera_optical" and cloud.topic == TOPIC
        expected = points.astype(np.float32)
        expected[(expected == 0).all(axis=-1)] = np.nan  # no return, in an organized cloud
        assert np.array_equal(cloud.points, expected, equal_nan=True)
        assert np.array_equal(segmenter(cloud.points), truth)
    (lidar,) = read_clouds(recording, "lidar/points")  # a missing leading slash is forgiven
    assert lidar.points.shape == (boxes.num_points, 3)
    assert np.array_equal(segmenter(lidar.points), unorganized[0][1])


# --- --write-bag: a labelled MCAP that keeps the input -------------------------------------------------------

def test_write_bag_adds_labels_and_a_workpiece_topic_and_keeps_the_rest(tmp_path, rule_model, boxes):
    scan_list = scans(boxes, True)
    scan_list = [(to_camera(p), t) for p, t in scan_list]
    (tmp_path / "T.json").write_text(json.dumps(T_WORLD_FROM_CAM.tolist()))
    recording = write_recording(tmp_path / "rec", "bag", cloud_messages(scan_list, WITH_EXTRAS))
    out, bag = tmp_path / "out", tmp_path / "labelled.mcap"
    # No --topic: the recording's only PointCloud2 topic is taken.
    assert main(["segment", str(recording), "--model", str(rule_model), "--out", str(out), "--extrinsics",
                 str(tmp_path / "T.json"), "--write-bag", str(bag)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["T.json", "labelled.mcap", "out", "rec"]  # no temp left
    assert json.loads((out / "summary.json").read_text())["write_bag"] == str(bag)
    layout = layout_dtype("f4", True, True)
    with AnyReader([bag]) as reader:
        assert {name: info.msgtype for name, info in reader.topics.items()} == {TOPIC: CLOUD,
                                                                                 TOPIC + "/workpiece": CLOUD}
        read = {}
        for connection, log_time, raw in reader.messages():
            read.setdefault(connection.topic, []).append((log_time, reader.deserialize(raw, connection.msgtype)))
    assert [len(read[TOPIC]), len(read[TOPIC + "/workpiece"])] == [2, 2]
    for index, (points, truth) in enumerate(scan_list):
        labels = np.load(out / folder_name(index) / "labels.npy").reshape(-1)
        assert np.array_equal(labels, truth.reshape(-1))
        extras = extras_of(points.size // 3)
        for topic in (TOPIC, TOPIC + "/workpiece"):
            log_time, message = read[topic][index]
            assert log_time == 10**9 * (index + 1) and message.header.frame_id == "camera_optical"
            assert (message.header.stamp.sec, message.header.stamp.nanosec) == STAMPS[index]
            assert message.is_bigendian
        log_time, labelled = read[TOPIC][index]
        assert (labelled.height, labelled.width) == (ROWS, COLS)
        assert [(f.name, f.offset, f.datatype) for f in labelled.fields][-1] == ("label", 24, 2)
        assert labelled.point_step == 28 and labelled.row_step == 28 * COLS  # row padding dropped, 4-byte steps
        records = labelled.data.reshape(ROWS * COLS, 28)
        assert np.array_equal(records[:, 24], labels)
        kept = records[:, :24].copy().view(layout).reshape(-1)  # every input field, byte for byte
        assert np.array_equal(np.stack([kept[a] for a in "xyz"], 1), points.reshape(-1, 3).astype(np.float32),
                              equal_nan=True)
        assert all(np.array_equal(kept[name], values) for name, values in extras.items())
        _, workpiece = read[TOPIC + "/workpiece"][index]
        on = labels == WORKPIECE
        assert (workpiece.height, workpiece.width, workpiece.point_step) == (1, int(on.sum()), 24)
        assert [f.name for f in workpiece.fields] == list(layout.names) and workpiece.is_dense
        assert np.array_equal(pointcloud2_to_points(workpiece), points.reshape(-1, 3)[on].astype(np.float32))
        assert np.array_equal(workpiece.data.reshape(-1, 24).copy().view(layout)["rgb"].reshape(-1),
                              extras["rgb"][on])
    # binseg reads its own output back: the label field is ignored, the camera-frame points are the input's.
    (again,) = [c for c in read_clouds(bag, TOPIC) if c.index == 0]
    assert np.array_equal(again.points, scan_list[0][0].astype(np.float32))


def test_a_failed_bag_leaves_nothing(tmp_path, boxes):
    (recorded,) = read_messages(write_recording(tmp_path / "rec", "mcap", cloud_messages(scans(boxes, False)[:1],
                                                                                          PLAIN_F32)))
    bag = tmp_path / "out" / "labelled.mcap"
    with pytest.raises(RuntimeError, match="robot stopped"):
        with LabelledBagWriter(bag) as writer:
            writer.write(recorded, np.zeros(boxes.num_points, np.uint8))
            raise RuntimeError("robot stopped")
    assert list((tmp_path / "out").iterdir()) == []
    with pytest.raises(InputError, match="labels must have one value per point"):
        with LabelledBagWriter(bag) as writer:
            writer.write(recorded, np.zeros(5, np.uint8))
    assert list((tmp_path / "out").iterdir()) == []


# --- decoding: layouts and refusals ---------------------------------------------------------------------------

def _message(points, *, fields=None, point_step=None, row_step=None, height=None, width=None, data=None,
             bigendian=False, xyz="f4"):
    order = ">" if bigendian else "<"
    points = np.asarray(points, dtype=order + xyz)
    size = points.dtype.itemsize
    fields = fields or [SimpleNamespace(name=a, offset=size * i, datatype={"f4": 7, "f8": 8}[xyz], count=1)
                        for i, a in enumerate("xyz")]
    return SimpleNamespace(height=height or 1, width=width or len(points), fields=fields, is_bigendian=bigendian,
                           point_step=point_step or 3 * size, row_step=row_step or len(points) * 3 * size,
                           data=points.tobytes() if data is None else data)


def test_pointcloud2_decoding_follows_the_fields():
    # Big-endian float64 with z first, a 2 x 2 organized cloud with 4 bytes of row padding.
    values = np.array([[[1.5, -2.0, 3.25], [np.inf, 0, 0]], [[7.0, 8.0, 9.0], [1e300, 0.5, 0.25]]])
    dtype = np.dtype({"names": ["z", "x", "y"], "formats": [">f8"] * 3, "offsets": [0, 8, 16], "itemsize": 28})
    records = np.zeros((2, 2), dtype)
    records["x"], records["y"], records["z"] = values[..., 0], values[..., 1], values[..., 2]
    data = np.zeros((2, 60), np.uint8)
    data[:, :56] = records.view(np.uint8).reshape(2, 56)
    fields = [SimpleNamespace(name=n, offset=dtype.fields[n][1], datatype=8, count=1) for n in dtype.names]
    message = SimpleNamespace(height=2, width=2, fields=fields, is_bigendian=True, point_step=28, row_step=60,
                              data=data.tobytes())
    points = pointcloud2_to_points(message)
    with np.errstate(over="ignore"):
        expected = values.astype(np.float32)
    expected[0, 1] = expected[1, 1] = np.nan  # inf, and 1e300 beyond float32, are missing points
    assert points.shape == (2, 2, 3) and points.dtype == np.float32
    assert np.array_equal(points, expected, equal_nan=True)


@pytest.mark.parametrize("change, message", [
    (dict(width=4), r"claims 4 x 1 points of 12 bytes \(48 bytes of data\) but carries 24 bytes"),
    (dict(width=2**20, height=2**20), r"claims 1048576 x 1048576 = 1,099,511,627,776 points, more than the 50,000,000"),
    (dict(width=0), r"holds no points"),
    (dict(height=2, width=1, row_step=4), r"row_step of at least width x point_step = 1 x 12 = 12 bytes, got 4"),
    (dict(fields=[SimpleNamespace(name="x", offset=0, datatype=7, count=1)]), r"must have fields x, y and z, got x"),
    (dict(fields=[SimpleNamespace(name=a, offset=2 * i, datatype=4, count=1) for i, a in enumerate("xyz")]),
     r"field x must be FLOAT32 or FLOAT64 .*got UINT16 \(4\)"),
    (dict(fields=[SimpleNamespace(name=a, offset=4 * i, datatype=7, count=1 + (a == "y")) for i, a in enumerate("xyz")]),
     r"field y must hold one value per point \(count 1\), got count 2"),
    (dict(fields=[SimpleNamespace(name=a, offset=4 * i + 4 * (a == "z"), datatype=7, count=1) for i, a in enumerate("xyz")]),
     r"field z \(4 bytes at offset 12\) must lie inside the point_step of 12 bytes"),
])
def test_lying_or_unreadable_messages_are_refused_before_allocating(change, message):
    good = _message([[0, 0, 0], [1, 1, 1]])
    assert pointcloud2_to_points(good).shape == (2, 3)
    assert MAX_POINTS == 50_000_000
    with pytest.raises(InputError, match=message):
        pointcloud2_to_points(SimpleNamespace(**{**vars(good), **change}))


def test_a_lying_message_is_reported_and_the_others_segmented(tmp_path, capsys, rule_model, boxes):
    (points, truth), _ = scans(boxes, False)
    messages = [(TOPIC, CLOUD, lambda ts: cloud_message(ts, points, stamp=STAMPS[0], width=2 * len(points)), 1),
                (TOPIC, CLOUD, lambda ts: cloud_message(ts, points, stamp=STAMPS[1]), 2)]
    recording = write_recording(tmp_path / "rec", "mcap", messages)
    out, bag = tmp_path / "out", tmp_path / "labelled.mcap"
    assert main(["segment", str(recording), "--model", str(rule_model), "--out", str(out), "--write-bag",
                 str(bag)]) == 2
    err = capsys.readouterr().err
    assert "message 0" in err and "but carries" in err and "1 of 2 messages failed" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert "but carries" in summary["messages"][0]["error"] and "error" not in summary["messages"][1]
    assert not (out / folder_name(0)).exists()
    assert np.array_equal(np.load(out / folder_name(1) / "labels.npy"), truth)
    assert [c.stamp for c in read_clouds(bag, TOPIC)] == [STAMPS[1]]  # the bag holds the segmented message


def test_damage_found_part_way_stops_the_run_and_leaves_no_bag(tmp_path, capsys, rule_model, boxes):
    import sqlite3

    scan_list = scans(boxes, False)
    recording = write_recording(tmp_path / "rec", "db3", cloud_messages(scan_list, PLAIN_F32))
    with sqlite3.connect(recording) as database:  # cut the second message short, as a failing disk would
        database.execute("UPDATE messages SET data = substr(data, 1, 100) WHERE id = 2")
    database.close()
    out, bag = tmp_path / "out", tmp_path / "labelled.mcap"
    assert main(["segment", str(recording), "--model", str(rule_model), "--out", str(out), "--write-bag",
                 str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"at message 1 of {TOPIC}: it is truncated, damaged or not a ROS 2 SQLite bag" in err
    assert "Traceback" not in err and not bag.exists() and not list(tmp_path.glob(".labelled.mcap*"))
    summary = json.loads((out / "summary.json").read_text())
    assert "at message 1" in summary["stopped"] and [m["index"] for m in summary["messages"]] == [0]
    assert np.array_equal(np.load(out / folder_name(0) / "labels.npy"), scan_list[0][1])


# --- bad recordings: one line, exit 2, nothing written ------------------------------------------------------

def _two_topics(kind, folder, boxes):
    points = scans(boxes, False)[0][0]
    return write_recording(folder, kind, [(TOPIC, CLOUD, lambda ts: cloud_message(ts, points), 1),
                                          ("/camera/image", "sensor_msgs/msg/Image", image_message, 2)])


def _without_metadata(folder, boxes):
    path = write_recording(folder, "db3-folder", [(TOPIC, CLOUD, lambda ts: cloud_message(ts, boxes.points), 1)])
    (path / "metadata.yaml").unlink()
    return path


def _truncated(kind, folder, boxes):
    path = write_recording(folder, kind, cloud_messages(scans(boxes, False), PLAIN_F32))
    cut = folder / f"cut{path.suffix}"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return cut


@pytest.mark.parametrize("make, extra, message", [
    (lambda f, b: _two_topics("bag", f, b), ["--topic", "/nope"],
     r"has no topic '/nope'; its topics: /camera/image \(sensor_msgs/msg/Image, 1 message\), /camera/points "
     r"\(sensor_msgs/msg/PointCloud2, 1 message\); give one with --topic"),
    (lambda f, b: _two_topics("mcap", f, b), ["--topic", "/camera/image"],
     r"topic /camera/image of recording .* carries sensor_msgs/msg/Image, not sensor_msgs/msg/PointCloud2; its "
     r"sensor_msgs/msg/PointCloud2 topics: /camera/points"),
    (lambda f, b: write_recording(f, "db3", [("/a", CLOUD, lambda ts: cloud_message(ts, b.points), 1),
                                             ("/b", CLOUD, lambda ts: cloud_message(ts, b.points), 2)]), [],
     r"has 2 sensor_msgs/msg/PointCloud2 topics \(/a, /b\); choose one with --topic"),
    (lambda f, b: _truncated("bag", f, b), [], r"cut\.bag: it is truncated, damaged or not a ROS 1 bag .*rosbag reindex"),
    (lambda f, b: _truncated("db3", f, b), [], r"cut\.db3.*: it is truncated, damaged or not a ROS 2 SQLite bag"),
    (lambda f, b: _truncated("mcap", f, b), [], r"cut\.mcap: it is truncated, damaged or not an MCAP file .*mcap recover"),
    (lambda f, b: (f / "garbage.bag").write_bytes(b"#ROSBAG V9.9 no" * 40) and f / "garbage.bag", [],
     r"garbage\.bag: it is truncated, damaged or not a ROS 1 bag"),
    (lambda f, b: (f / "rec.zip").write_bytes(b"PK") and f / "rec.zip", ["--topic", TOPIC],
     r"unknown recording type \.zip for .*; give a ROS 1 \.bag, a ROS 2 \.db3 or \.mcap file"),
    (_without_metadata, ["--topic", TOPIC],
     r"recording folder .* has no metadata\.yaml, so it is not a ROS 2 bag folder; give the storage file inside "
     r"it \(rec\.db3\)"),
    (lambda f, b: _two_topics("mcap", f, b), ["--write-bag", "{tmp}/labelled.bag"],
     r"--write-bag must name a \.mcap file .*labelled\.bag; e\.g\. labelled\.mcap"),
    (lambda f, b: _two_topics("mcap", f, b), ["{tmp}/scan.npy"], r"give one ROS recording at a time, got 2 inputs"),
    (lambda f, b: f.parent / "scan.npy", ["{tmp}/scan.npy", "--topic", TOPIC],
     r"--topic and --write-bag apply to one ROS recording .*got 2 inputs"),
    (lambda f, b: _two_topics("bag", f, b), ["--extrinsics", "{tmp}/scan.npy"],
     r"extrinsics .*scan\.npy must be a 4x4 matrix, got shape \(2091, 3\)"),
    (lambda f, b: _two_topics("bag", f, b), ["--extrinsics", "{tmp}/scan.npy", "--frame", "camera"],
     r"give either --extrinsics \(camera-to-world\) or --frame camera, not both"),
], ids=["no-such-topic", "wrong-type", "two-cloud-topics", "truncated-bag", "truncated-db3", "truncated-mcap",
        "garbage-bag", "unknown-type", "folder-without-metadata", "write-bag-suffix", "recording-and-file",
        "topic-with-files", "bad-extrinsics", "extrinsics-and-camera-frame"])
def test_bad_recordings_exit_2_with_one_line(tmp_path, capsys, rule_model, boxes, make, extra, message):
    import re

    (tmp_path / "rec").mkdir()
    recording = make(tmp_path / "rec", boxes)
    np.save(tmp_path / "scan.npy", boxes.points)
    out = tmp_path / "out"
    extra = [item.format(tmp=tmp_path) for item in extra]
    assert main(["segment", str(recording), *extra, "--model", str(rule_model), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("binseg segment: error: ") and len(err.splitlines()) == 1 and "Traceback" not in err
    assert re.search(message, err), err
    assert not out.exists() and not (tmp_path / "labelled.mcap").exists()


def test_read_clouds_level_turns_a_tilted_cameras_clouds_level_once(tmp_path):
    """--frame level on a recording: a camera tilted 25 degrees over a table (camera-frame clouds); every cloud
    comes out with the table level (its points' heights spread by their 2 mm noise only), the same rotation
    for all (levelled on the first), and extrinsics beside it are refused."""
    from scipy.spatial.transform import Rotation

    from binseg.io.clouds import T_UP_FROM_CAM
    from binseg.io.rosbag import placement_transform

    rng = np.random.default_rng(3)
    table = np.column_stack([rng.uniform(-0.5, 0.5, (4000, 2)), rng.normal(-1.2, 0.002, 4000)])
    tilted = table @ Rotation.from_euler("y", 25.0, degrees=True).as_matrix().T
    first, second = tilted @ T_UP_FROM_CAM[:3, :3].T, (tilted + [0.0, 0.0, 0.01]) @ T_UP_FROM_CAM[:3, :3].T
    messages = [(TOPIC, CLOUD, lambda ts, p=p: cloud_message(ts, p, PLAIN_F64), 10**9 * (i + 1))
                for i, p in enumerate((first, second))]
    recording = write_recording(tmp_path, "mcap", messages)
    clouds = list(read_clouds(recording, TOPIC, frame="level"))
    for cloud in clouds:
        assert np.std(cloud.points[:, 2]) < 0.003  # 25 degrees off, the heights would spread by 0.12 m
    # One rotation for both: the second cloud is the first moved by 1 cm along the tilted frame's z.
    moved = clouds[1].points.astype(np.float64) - clouds[0].points.astype(np.float64)
    np.testing.assert_allclose(moved, np.broadcast_to(moved[0], moved.shape), atol=1e-5)
    with pytest.raises(InputError, match="not both"):
        placement_transform(extrinsics=np.eye(4), frame="level")


def test_segment_recording_levels_a_tilted_cameras_clouds(tmp_path, rule_model, boxes):
    """`binseg segment REC --frame level`: clouds of the box scene from a camera tilted 20 degrees (its own frame,
    no extrinsics) come out labelled as the hand truth, as with the true extrinsics; --frame camera (no levelling)
    labels the tilted floor's high side workpiece."""
    from scipy.spatial.transform import Rotation

    from binseg.io.clouds import T_UP_FROM_CAM

    (points, truth), _ = scans(boxes, True)
    centre = np.nanmean(points.reshape(-1, 3), axis=0)
    tilted = (points.reshape(-1, 3) - centre) @ Rotation.from_euler("x", 20, degrees=True).as_matrix().T
    camera = (tilted + [0.0, 0.0, -0.6]) @ T_UP_FROM_CAM[:3, :3].T          # 0.6 m below a camera looking down
    recording = write_recording(tmp_path / "rec", "mcap", cloud_messages([(camera.reshape(ROWS, COLS, 3), truth)],
                                                                          PLAIN_F64))
    labels = {}
    for frame in ("level", "camera"):
        assert main(["segment", str(recording), "--model", str(rule_model), "--frame", frame,
                     "--out", str(tmp_path / frame)]) == 0
        labels[frame] = np.load(tmp_path / frame / folder_name(0) / "labels.npy")
    assert np.array_equal(labels["level"], truth)
    assert (labels["camera"] != truth).mean() > 0.1


@pytest.mark.parametrize("organized", [True, False])
def test_segment_recording_auto_levels_camera_frame_driver_clouds(tmp_path, rule_model, capsys, organized):
    """A driver's cloud in its camera's frame (a pinhole grid over a floor with a pit), recorded organized, or
    unorganized with a fifth of its pixels dropped (one row, as drivers that drop NaNs publish it): the default
    --frame auto reads it as --frame level does (the same labels) and says so."""
    from binseg.io.camera import Intrinsics, depth_to_points

    rows, cols = np.mgrid[0:40, 0:50]
    depth = 0.6 + 0.03 * ((rows - 20) ** 2 + (cols - 25) ** 2 < 80)
    cloud = depth_to_points(depth.astype(np.float32), Intrinsics(fx=60.0, fy=60.0, cx=24.5, cy=19.5)).reshape(40, 50, 3)
    if not organized:
        cloud = cloud.reshape(-1, 3)[np.random.default_rng(2).random(40 * 50) > 0.2]
    recording = write_recording(tmp_path / "rec", "mcap", cloud_messages([(cloud, None)], PLAIN_F64))
    labels, notes = {}, {}
    for frame in ("auto", "level"):
        assert main(["segment", str(recording), "--model", str(rule_model), "--frame", frame,
                     "--out", str(tmp_path / frame)]) == 0
        notes[frame] = "read as --frame level" in capsys.readouterr().err
        labels[frame] = np.load(tmp_path / frame / folder_name(0) / "labels.npy")
    assert notes == {"auto": True, "level": False}
    assert np.array_equal(labels["auto"], labels["level"]) and labels["auto"].any()
