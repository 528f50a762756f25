"""binseg.io: every supported cloud format, depth images with intrinsics, units, frames, and bad files."""

import json

import cv2
import numpy as np
import pytest

from binseg._checks import InputError
from binseg.io.camera import Intrinsics, depth_to_points, read_extrinsics, read_intrinsics
from binseg.io.clouds import read_cloud, write_ply
from binseg.io.layout import read_dataset_scans

POINTS = np.array([[0.0, 0.1, 0.2], [1.0, 1.1, 1.2], [-0.5, 0.25, 0.75]], np.float32)


def test_ply_binary_written_by_us_and_ascii_written_by_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    write_ply(tmp_path / "ours.ply", POINTS, colors=np.full((3, 3), 7, np.uint8))
    assert np.allclose(read_cloud(tmp_path / "ours.ply").points, POINTS)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS.astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "ascii.ply"), cloud, write_ascii=True)
    assert b"format ascii" in (tmp_path / "ascii.ply").read_bytes()[:100]
    assert np.allclose(read_cloud(tmp_path / "ascii.ply").points, POINTS)


def test_organized_pcd_with_nan_keeps_its_shape(tmp_path):
    text = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            "WIDTH 2\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n"
            "0 0 1\nnan nan nan\n1 0 1\n0 1 2\n")
    (tmp_path / "org.pcd").write_text(text)
    cloud = read_cloud(tmp_path / "org.pcd")
    assert cloud.organized_shape == (2, 2)
    assert cloud.is_valid.tolist() == [True, False, True, True]
    assert np.allclose(cloud.points[3], [0, 1, 2])


def test_npy_npz_and_organized_zero_points(tmp_path):
    np.save(tmp_path / "flat.npy", POINTS)
    assert np.allclose(read_cloud(tmp_path / "flat.npy").points, POINTS)
    np.savez(tmp_path / "named.npz", points=POINTS, other=np.zeros(2))
    assert np.allclose(read_cloud(tmp_path / "named.npz").points, POINTS)
    organized = np.zeros((2, 3, 3), np.float32)
    organized[0, 0] = [0.1, 0.2, 0.3]
    organized[1, 2] = [np.nan, 0, 0]
    organized[1, 1] = [0.4, 0.5, 0.6]
    np.save(tmp_path / "organized.npy", organized)
    cloud = read_cloud(tmp_path / "organized.npy")
    assert cloud.organized_shape == (2, 3)
    assert cloud.is_valid.tolist() == [True, False, False, False, True, False]


def test_text_tables(tmp_path):
    (tmp_path / "a.xyz").write_text("0 0.1 0.2\n1 1.1 1.2\n-0.5 0.25 0.75\n")
    (tmp_path / "b.csv").write_text("x,y,z,intensity\n0,0.1,0.2,9\n1,1.1,1.2,9\n-0.5,0.25,0.75,9\n")
    for name in ("a.xyz", "b.csv"):
        assert np.allclose(read_cloud(tmp_path / name).points, POINTS)


def test_units_convert_on_load(tmp_path):
    np.save(tmp_path / "mm.npy", POINTS * 1000)
    assert np.allclose(read_cloud(tmp_path / "mm.npy", units="mm").points, POINTS, atol=1e-6)
    np.save(tmp_path / "in.npy", np.array([[1.0, 2.0, 3.0]], np.float32))
    assert np.allclose(read_cloud(tmp_path / "in.npy", units="inch").points, [[0.0254, 0.0508, 0.0762]])
    with pytest.raises(InputError, match="units must be one of"):
        read_cloud(tmp_path / "in.npy", units="furlong")


def test_depth_image_back_projection_by_hand():
    K = Intrinsics(fx=100.0, fy=200.0, cx=1.0, cy=0.5, width=3, height=2)
    points = depth_to_points(np.array([[2.0, 0.0, 1.0], [1.0, 1.0, np.nan]]), K)
    # pixel (u=0, v=0), z=2: x = (0-1)*2/100 = -0.02, y = (0-0.5)*2/200 = -0.005
    assert np.allclose(points[0], [-0.02, -0.005, 2.0])
    assert np.allclose(points[2], [0.01, -0.0025, 1.0])
    assert np.isnan(points[1]).all() and np.isnan(points[5]).all()


def test_depth_npy_and_png_in_camera_frame(tmp_path):
    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1.5, "cy": 1.0, "width": 4, "height": 2}))
    depth = np.full((2, 4), 1.5, np.float32)
    depth[0, 0] = 0
    np.save(tmp_path / "depth.npy", depth)
    cloud = read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json")
    assert cloud.organized_shape == (2, 4)
    # No extrinsics: camera frame turned z up, height = -distance.
    assert np.allclose(cloud.points[cloud.is_valid][:, 2], -1.5)
    assert not cloud.is_valid[0]
    cv2.imwrite(str(tmp_path / "depth.png"), (depth * 1000).astype(np.uint16))
    from_png = read_cloud(tmp_path / "depth.png", intrinsics=tmp_path / "K.json", depth_scale=0.001)
    assert np.allclose(from_png.points, cloud.points, equal_nan=True)


def _baseline_tiff(path, image: np.ndarray) -> None:
    """An uncompressed little-endian TIFF of a float32 (H, W, C) image, samples interleaved in file order, written
    from the TIFF 6.0 spec's tags alone (no imaging library: the reader under test must not check itself)."""
    import struct

    rows, cols, channels = image.shape
    data = np.ascontiguousarray(image, dtype="<f4").tobytes()
    arrays_at = 8 + len(data)  # BitsPerSample and SampleFormat, one SHORT per channel, after the pixels
    arrays = struct.pack(f"<{2 * channels}H", *[32] * channels, *[3] * channels)

    def per_channel(values_at: int, value: int) -> bytes:  # a SHORT array: inline when it fits 4 bytes
        return struct.pack("<HH", value, 0) if channels == 1 else struct.pack("<I", values_at)

    short, long_ = (lambda value: struct.pack("<HH", value, 0)), (lambda value: struct.pack("<I", value))
    entries = [(256, 4, 1, long_(cols)), (257, 4, 1, long_(rows)), (258, 3, channels, per_channel(arrays_at, 32)),
               (259, 3, 1, short(1)), (262, 3, 1, short(2 if channels == 3 else 1)), (273, 4, 1, long_(8)),
               (277, 3, 1, short(channels)), (278, 4, 1, long_(rows)), (279, 4, 1, long_(len(data))),
               (284, 3, 1, short(1)), (339, 3, channels, per_channel(arrays_at + 2 * channels, 3))]
    ifd = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHI", tag, kind, count) + value
                                                     for tag, kind, count, value in entries) + struct.pack("<I", 0)
    path.write_bytes(b"II*\x00" + struct.pack("<I", arrays_at + len(arrays)) + data + arrays + ifd)


def test_tiff_depth_maps_and_xyz_clouds(tmp_path):
    """A float depth map in mm (--units mm), a 16-bit one (depth scale) and a three-channel X, Y, Z cloud, each a TIFF
    as sensors export them: the same points as the depth array read with intrinsics; a bad TIFF gets one clear error."""
    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1.5, "cy": 1.0, "width": 4, "height": 2}))
    depth = np.array([[0.0, 1.5, 1.25, 1.5], [1.0, 1.5, 1.5, 2.0]], np.float32)
    np.save(tmp_path / "depth.npy", depth)
    expected = read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json")
    _baseline_tiff(tmp_path / "depth_mm.tif", (depth * 1000)[:, :, None])
    from_float = read_cloud(tmp_path / "depth_mm.tif", intrinsics=tmp_path / "K.json", units="mm")
    assert from_float.organized_shape == (2, 4)
    np.testing.assert_allclose(from_float.points, expected.points, rtol=1e-6, equal_nan=True)
    cv2.imwrite(str(tmp_path / "depth16.tiff"), (depth * 1000).astype(np.uint16))
    from_counts = read_cloud(tmp_path / "depth16.tiff", intrinsics=tmp_path / "K.json", depth_scale=0.001)
    np.testing.assert_allclose(from_counts.points, expected.points, rtol=1e-6, equal_nan=True)
    # The organized XYZ cloud of the same depth, in its camera's frame, mm; no return = (0, 0, 0).
    camera = read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json", frame="world").points
    xyz = np.nan_to_num(camera, nan=0.0).reshape(2, 4, 3) * 1000
    _baseline_tiff(tmp_path / "cloud.tif", xyz)
    cloud = read_cloud(tmp_path / "cloud.tif", units="mm", frame="world")
    assert cloud.organized_shape == (2, 4)
    np.testing.assert_allclose(cloud.points, camera, rtol=1e-6, atol=1e-9, equal_nan=True)
    with pytest.raises(InputError, match="needs pinhole intrinsics"):
        read_cloud(tmp_path / "depth_mm.tif")
    cv2.imwrite(str(tmp_path / "grey.tif"), np.zeros((2, 4), np.uint8))
    with pytest.raises(InputError, match="must be a depth map"):
        read_cloud(tmp_path / "grey.tif", intrinsics=tmp_path / "K.json")
    (tmp_path / "broken.tif").write_bytes(b"II*\x00" + b"\x07" * 40)
    with pytest.raises(InputError, match="could not read .* as a TIFF"):
        read_cloud(tmp_path / "broken.tif", intrinsics=tmp_path / "K.json")


def test_images_claiming_gigapixels_are_refused_before_decoding(tmp_path):
    """A PNG or TIFF (either byte order, classic or BigTIFF) whose header claims 100,000 x 100,000 pixels is refused
    by its header alone, with a message naming the file, as is a mask of a PhoXi folder; OpenCV would allocate the
    claimed 20 GB first. The image of a real sensor's size reads."""
    import struct
    import zlib

    from binseg.io.clouds import MAX_IMAGE_PIXELS, check_image_size

    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1.5, "cy": 1.0}))
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    (tmp_path / "bomb.png").write_bytes(png + b"\x00" * 64)
    tiffs = {"le.tif": b"II" + struct.pack("<HI", 42, 8) + struct.pack("<H", 2)
             + struct.pack("<HHII", 256, 4, 1, 100_000) + struct.pack("<HHII", 257, 4, 1, 100_000),
             "be.tiff": b"MM" + struct.pack(">HI", 42, 8) + struct.pack(">H", 2)
             + struct.pack(">HHIHH", 256, 3, 1, 60_000, 0) + struct.pack(">HHIHH", 257, 3, 1, 60_000, 0),
             "big.tif": b"II" + struct.pack("<HHHQ", 43, 8, 0, 16) + struct.pack("<Q", 2)
             + struct.pack("<HHQQ", 256, 16, 1, 100_000) + struct.pack("<HHQQ", 257, 16, 1, 100_000)}
    for name, data in tiffs.items():
        (tmp_path / name).write_bytes(data + struct.pack("<I", 0))
    for name in ("bomb.png", *tiffs):
        with pytest.raises(InputError, match=f"{name} claims a .* image, more than"):
            read_cloud(tmp_path / name, intrinsics=tmp_path / "K.json")
    phoxi = tmp_path / "phoxi"
    phoxi.mkdir()
    (phoxi / "cam.intr").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1.5, "cy": 1.0}))
    (phoxi / "cam.tf").write_text("cam\nworld\n0 0 1\n1 0 0\n0 1 0\n0 0 1\n")
    np.save(phoxi / "depth_0.npy", np.ones((2, 4, 1), np.float32))
    (phoxi / "segmask_0.png").write_bytes(png + b"\x00" * 64)
    with pytest.raises(InputError, match="segmask_0.png claims"):
        read_dataset_scans(phoxi)
    cv2.imwrite(str(tmp_path / "sensor.png"), np.zeros((1544, 2064), np.uint16))
    check_image_size(tmp_path / "sensor.png")  # a PhoXi-sized image passes
    assert 1544 * 2064 < MAX_IMAGE_PIXELS


def test_camera_to_z_up_turns_about_the_camera_x_axis(tmp_path):
    # A camera looking down: image right (+u) stays +x, image up (-v) becomes +y, distance becomes -z.
    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1.5, "cy": 1.0, "width": 4, "height": 2}))
    np.save(tmp_path / "depth.npy", np.full((2, 4), 1.5, np.float32))
    points = read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json").points
    # pixel (row 0, col 1): camera x = (1 - 1.5) * 1.5 / 100 = -0.0075, camera y = (0 - 1) * 1.5 / 100 = -0.015
    assert np.allclose(points[1], [-0.0075, 0.015, -1.5])
    # pixel (row 1, col 3): camera x = 0.0225, y = 0 -> a right-handed z-up frame keeps x
    assert np.allclose(points[7], [0.0225, 0.0, -1.5])
    turned = read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json", frame="world").points
    assert np.allclose(turned[1], [-0.0075, -0.015, 1.5])  # --frame world: the camera frame unchanged


def test_intrinsics_must_match_image(tmp_path):
    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 1, "cy": 1, "width": 640, "height": 480}))
    np.save(tmp_path / "depth.npy", np.ones((2, 4), np.float32))
    with pytest.raises(InputError, match="intrinsics image size 640x480 does not match the depth image 4x2"):
        read_cloud(tmp_path / "depth.npy", intrinsics=tmp_path / "K.json")
    with pytest.raises(InputError, match="reads as a depth image; give --intrinsics"):
        read_cloud(tmp_path / "depth.npy")
    (tmp_path / "bad.json").write_text(json.dumps({"fx": 100}))
    with pytest.raises(InputError, match="missing fy, cx, cy"):
        read_intrinsics(tmp_path / "bad.json")


@pytest.mark.parametrize("record, message", [
    ({"fx": "abc", "fy": 500, "cx": 2, "cy": 1}, "intrinsics fx in .* must be a finite number of pixels, got 'abc'"),
    ({"fx": 500, "fy": 500, "cx": "1.5", "cy": 1}, "intrinsics cx in .* got '1.5'; write it as a JSON number"),
    ({"fx": 500, "fy": True, "cx": 2, "cy": 1}, "intrinsics fy in .* got True"),
    ({"fx": 500, "fy": 500, "cx": 2, "cy": None}, "intrinsics cy in .* got None"),
    ({"fx": 500, "fy": 500, "cx": 2, "cy": 1, "width": "wide"}, "intrinsics width in .* whole number of pixels, got 'wide'"),
    ({"fx": 500, "fy": 500, "cx": 2, "cy": 1, "height": 2.5}, "intrinsics height in .* got 2.5"),
    ({"fx": 500, "fy": 500, "cx": 2, "cy": 1, "width": -4}, "intrinsics width in .* got -4"),
    ({"K": [500, 0, 2]}, "intrinsics K in .* must be a 3x3 matrix of 9 finite numbers, got 3 numbers"),
    ({"K": [[500, 0, 2], [0, "a", 1], [0, 0, 1]]}, "intrinsics K in .* got unreadable entries"),
    ({"K": [[500, 0, 2], [0, 500], [0, 0, 1]]}, "intrinsics K in .* got unreadable entries"),
    ({"K": "500 0 2 0 500 1 0 0 1"}, "intrinsics K in .* got unreadable entries"),
])
def test_malformed_intrinsics_name_the_field(tmp_path, record, message):
    (tmp_path / "K.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match=message):
        read_intrinsics(tmp_path / "K.json")


def test_intrinsics_from_k_and_from_fields_agree(tmp_path):
    (tmp_path / "K.json").write_text(json.dumps({"K": [[500, 0, 2.5], [0, 400, 1.5], [0, 0, 1]], "width": 6}))
    assert read_intrinsics(tmp_path / "K.json") == Intrinsics(fx=500.0, fy=400.0, cx=2.5, cy=1.5, width=6)
    (tmp_path / "K.json").write_text(json.dumps({"_fx": 500, "_fy": 400, "_cx": 2.5, "_cy": 1.5, "height": 4.0}))
    assert read_intrinsics(tmp_path / "K.json") == Intrinsics(fx=500.0, fy=400.0, cx=2.5, cy=1.5, height=4)
    # autolab's .intr layout: "_K": 0 beside the numbers
    (tmp_path / "K.json").write_text(json.dumps({"_fx": 500, "_fy": 400, "_cx": 2.5, "_cy": 1.5, "_K": 0}))
    assert read_intrinsics(tmp_path / "K.json") == Intrinsics(fx=500.0, fy=400.0, cx=2.5, cy=1.5)


def test_extrinsics_formats(tmp_path):
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.1, 0.2, 0.3]
    (tmp_path / "T.json").write_text(json.dumps({"T_world_from_cam": T.tolist()}))
    np.save(tmp_path / "T.npy", T)
    np.savetxt(tmp_path / "T.txt", T)
    (tmp_path / "cam.tf").write_text("cam\nworld\n0.1 0.2 0.3\n0 -1 0\n1 0 0\n0 0 1\n")
    for name in ("T.json", "T.npy", "T.txt", "cam.tf"):
        assert np.allclose(read_extrinsics(tmp_path / name), T), name
    np.save(tmp_path / "p.npy", POINTS)
    moved = read_cloud(tmp_path / "p.npy", extrinsics=tmp_path / "T.json").points
    assert np.allclose(moved, POINTS @ T[:3, :3].T + T[:3, 3], atol=1e-6)


def test_extrinsics_must_be_rigid_and_invertible(tmp_path):
    singular = np.eye(4)
    singular[2, 2] = 0
    np.save(tmp_path / "singular.npy", singular)
    with pytest.raises(InputError, match="must be invertible"):
        read_extrinsics(tmp_path / "singular.npy")
    np.save(tmp_path / "scaled.npy", np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(InputError, match="rigid transform"):
        read_extrinsics(tmp_path / "scaled.npy")
    np.save(tmp_path / "shape.npy", np.eye(3))
    with pytest.raises(InputError, match="4x4 matrix, got shape"):
        read_extrinsics(tmp_path / "shape.npy")


@pytest.mark.parametrize("content, message", [
    (b"", "is an empty file"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\x00" * 100, "is truncated: its header needs 12000 bytes"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n0 0 0\n", "is truncated: it declares 3 rows but holds 1"),
    (b"solid cube\nfacet normal 0 0 1\n", "is not a PLY file"),
    (b"ply\nformat ascii 1.0\nelement vertex abc\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n0 0 0\n", "damaged PLY header: 'element vertex abc' must read 'element <name> <count>'"),
    (b"ply\nformat ascii 1.0\nelement vertex\nproperty float x\nend_header\n0\n", "'element vertex' must read"),
    (b"ply\nformat ascii 1.0\nelement vertex -3\nproperty float x\nend_header\n0\n", "whole-number count"),
    (b"ply\nformat\nelement vertex 1\nproperty float\nend_header\n0\n", "'property float' must read"),
])
def test_truncated_or_empty_ply(tmp_path, content, message):
    (tmp_path / "bad.ply").write_bytes(content)
    with pytest.raises(InputError, match=message):
        read_cloud(tmp_path / "bad.ply")


def test_bad_files(tmp_path):
    (tmp_path / "cloud.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="unknown point-cloud file type .obj"):
        read_cloud(tmp_path / "cloud.obj")
    with pytest.raises(FileNotFoundError, match="input cloud not found"):
        read_cloud(tmp_path / "missing.ply")
    np.save(tmp_path / "full.npy", POINTS)
    (tmp_path / "cut.npy").write_bytes((tmp_path / "full.npy").read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated or not a NumPy file"):
        read_cloud(tmp_path / "cut.npy")
    np.save(tmp_path / "nan.npy", np.full((5, 3), np.nan, np.float32))
    with pytest.raises(InputError, match="no valid points: all 5 are NaN"):
        read_cloud(tmp_path / "nan.npy")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3), np.float32))
    with pytest.raises(InputError, match="has no points"):
        read_cloud(tmp_path / "empty.npy")
    np.save(tmp_path / "wrong.npy", np.zeros((4, 5), np.float32))
    with pytest.raises(InputError, match="depth image"):
        read_cloud(tmp_path / "wrong.npy")
    np.save(tmp_path / "wrong4d.npy", np.zeros((2, 2, 2, 2), np.float32))
    with pytest.raises(InputError, match=r"must hold an \(N, 3\) or \(H, W, 3\) array"):
        read_cloud(tmp_path / "wrong4d.npy")
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    with pytest.raises(InputError, match="at least 3 columns"):
        read_cloud(tmp_path / "bad.csv")


def test_dataset_cloud_npz_keeps_its_labels(tmp_path):
    points = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3) + 1
    labels = np.array([[0, 1, 1], [0, 255, 1]], np.uint8)
    np.savez(tmp_path / "cloud.npz", points=points, labels=labels)
    cloud = read_cloud(tmp_path / "cloud.npz")
    assert cloud.organized_shape == (2, 3)
    assert cloud.labels.tolist() == [0, 1, 1, 0, 255, 1]
    np.savez(tmp_path / "bad.npz", points=points, labels=np.zeros(4, np.uint8))
    with pytest.raises(InputError, match="labels must have one value per point"):
        read_cloud(tmp_path / "bad.npz")


def test_scan_roi_makes_outside_points_missing(tmp_path):
    from binseg.io.layout import Scan, read_scan, write_dataset_info, write_scan
    from binseg.types import IGNORE

    points = np.array([[[0.0, 0.0, 0.1], [0.5, 0.0, 0.2]], [[0.0, -0.3, 0.0], [0.1, 0.1, 0.0]]], np.float32)
    labels = np.array([[1, 1], [0, 0]], np.uint8)
    write_dataset_info(tmp_path, {"name": "t"})
    folder = write_scan(tmp_path, 0, Scan(points=points, labels=labels, meta={"roi_xy": [-0.2, 0.2, -0.2, 0.2]}))
    scan = read_scan(folder)
    assert np.isnan(scan.points[0, 1]).all() and np.isnan(scan.points[1, 0]).all()
    assert scan.labels.tolist() == [[1, IGNORE], [IGNORE, 0]]
    raw = read_scan(folder, apply_roi=False)
    assert np.array_equal(raw.points, points) and np.array_equal(raw.labels, labels)
    write_scan(tmp_path, 1, Scan(points=points, labels=labels, meta={"roi_xy": [0.2, -0.2, 0, 1]}))
    with pytest.raises(InputError, match="roi_xy must be"):
        read_scan(tmp_path / "scans" / "000001")


def test_atomic_writes_leave_no_temp_file_and_usual_permissions(tmp_path):
    from binseg.io import atomic

    path = atomic.atomic_write_bytes(tmp_path / "a" / "file.bin", b"123")
    assert path.read_bytes() == b"123"
    assert [p.name for p in path.parent.iterdir()] == ["file.bin"]
    with open(tmp_path / "plain.bin", "wb") as file:
        file.write(b"1")
    # as open() would make it, not mkstemp's 0600
    assert (path.stat().st_mode & 0o777) == ((tmp_path / "plain.bin").stat().st_mode & 0o777)


def test_importing_atomic_leaves_the_umask_alone():
    import subprocess
    import sys

    # A fresh interpreter with an unusual umask: importing binseg.io must not touch it.
    code = ("import os; os.umask(0o027); import binseg.io.atomic; import binseg.segment; "
            "print(oct(os.umask(0o022)))")
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert output.strip() == "0o27"


def _truncations(data: bytes):
    """The file cut at the start, inside the zip directory, inside the data, and one byte short."""
    return {"start": data[:10], "half": data[:len(data) // 2], "directory": data[:-30], "one byte": data[:-1]}


@pytest.mark.parametrize("cut", ["start", "half", "directory", "one byte"])
def test_a_truncated_npz_is_one_clear_error_everywhere(tmp_path, cut):
    from binseg.autolabel.files import LabelMapRecord, read_label_map, write_label_map
    from binseg.io.layout import Scan, read_scan, write_dataset_info, write_scan
    from binseg.io.npz import DamagedFileError
    from binseg.types import Grid

    points = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    write_dataset_info(tmp_path, {"name": "t"})
    folder = write_scan(tmp_path, 0, Scan(points=points, labels=np.zeros(200, np.uint8), meta={}))
    cloud = folder / "cloud.npz"
    cloud.write_bytes(_truncations(cloud.read_bytes())[cut])
    with pytest.raises(DamagedFileError, match=r"scan file .*cloud.npz is damaged or truncated \(.+\); delete "
                                               "the scan folder and regenerate it"):
        read_scan(folder)
    with pytest.raises(DamagedFileError, match=r"point-cloud file .*cloud.npz is damaged or truncated"):
        read_cloud(cloud)
    label_map = tmp_path / "map.npz"
    write_label_map(label_map, LabelMapRecord(cells=np.zeros((4, 5), np.uint8), grid=Grid((0, 0), 0.01, (4, 5)),
                                              point_labels=np.zeros(200, np.uint8)))
    label_map.write_bytes(_truncations(label_map.read_bytes())[cut])
    with pytest.raises(DamagedFileError, match="label map .*map.npz is damaged or truncated"):
        read_label_map(label_map)


def test_a_bit_flip_inside_a_compressed_npz_is_caught_by_its_crc(tmp_path):
    from binseg.io.npz import DamagedFileError, read_npz
    from binseg.io.atomic import atomic_write_npz

    path = atomic_write_npz(tmp_path / "a.npz", compress=False, points=np.zeros((1000, 3), np.float32))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the stored array: the zip's CRC-32 no longer matches
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedFileError, match="a.npz is damaged or truncated"):
        read_npz(path)
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(DamagedFileError, match="single .npy array, not an .npz archive"):
        read_npz(tmp_path / "single.npy")
    with pytest.raises(FileNotFoundError):
        read_npz(tmp_path / "missing.npz")


@pytest.mark.parametrize("failing", ["write", "fsync"])
def test_a_full_disk_is_one_clear_error_and_leaves_no_temp_file(tmp_path, monkeypatch, failing):
    import errno
    import os

    from binseg.io import atomic

    target = tmp_path / "out" / "report.json"
    atomic.atomic_write_json(target, {"old": True})  # an earlier, whole file must survive the failed write

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, failing, full)
    with pytest.raises(atomic.DiskFullError, match=r"no space left on the disk of .*out while writing report.json "
                                                   r"\(\d+ bytes\); free some space or choose another output"):
        atomic.atomic_write_json(target, {"new": list(range(100))})
    monkeypatch.undo()
    assert [p.name for p in target.parent.iterdir()] == ["report.json"]
    assert json.loads(target.read_text()) == {"old": True}


def test_a_full_disk_reaches_the_cli_as_one_line_exit_2(tmp_path, monkeypatch, capsys):
    import errno
    import os

    from binseg.cli import main

    np.save(tmp_path / "cloud.npy", np.random.default_rng(0).uniform(0, 0.05, (500, 3)).astype(np.float32))
    real_write = os.write
    writes = []

    def write(handle, data):  # the third file of the output folder hits a full disk
        writes.append(handle)
        if len(writes) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(handle, data)

    monkeypatch.setattr(os, "write", write)
    assert main(["project", str(tmp_path / "cloud.npy"), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("binseg project: error: no space left on the disk of") and error.count("\n") == 1
    assert not [p for p in (tmp_path / "out").rglob("*") if p.name.endswith(".tmp")]


def test_other_write_errors_pass_through_unchanged(tmp_path, monkeypatch):
    import errno
    import os

    from binseg.io import atomic

    def broken(*args):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "fsync", broken)
    with pytest.raises(OSError) as raised:
        atomic.atomic_write_bytes(tmp_path / "f.bin", b"x")
    monkeypatch.undo()
    assert raised.value.errno == errno.EIO and not isinstance(raised.value, atomic.DiskFullError)
    assert list(tmp_path.iterdir()) == []


def _tilted_table_cloud(tilt_deg: float, seed: int = 0, axis: str = "x") -> tuple[np.ndarray, np.ndarray]:
    """A z-up cloud of a 1 x 1 m table 2 mm noisy and a 0.4 x 0.5 m wall (normal +y) standing on it, turned
    tilt_deg about the axis (a sensor tilted by as much, its cloud flipped z up), and the rotation used."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    table = np.column_stack([rng.uniform(-0.5, 0.5, (6000, 2)), rng.normal(-1.5, 0.002, 6000)])
    wall = np.column_stack([rng.uniform(-0.2, 0.2, 3000), rng.normal(0.1, 0.002, 3000), rng.uniform(-1.5, -1.0, 3000)])
    rotation = Rotation.from_euler(axis, tilt_deg, degrees=True).as_matrix()
    return np.concatenate([table, wall]) @ rotation.T, rotation


@pytest.mark.parametrize("tilt", [0.0, 20.0, 35.0])
def test_level_transform_turns_the_largest_upward_plane_level(tilt):
    """The table's normal (the rotation's z column, known by construction) goes to +z within 0.1 degree; the
    wall, a plane too, is not taken for the support."""
    from binseg.io.camera import level_transform

    cloud, rotation = _tilted_table_cloud(tilt)
    transform = level_transform(cloud)
    normal = transform[:3, :3] @ rotation @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(normal[2], -1, 1))) < 0.1
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-9)


def test_level_transform_refuses_a_cloud_with_no_upward_plane():
    from binseg.io.camera import level_transform

    cloud, _ = _tilted_table_cloud(60.0, axis="y")  # the table 60 degrees off (past LEVEL_MAX_TILT_DEG), the wall 90
    with pytest.raises(InputError, match="--extrinsics"):
        level_transform(cloud)
    with pytest.raises(InputError, match="at least 100"):
        level_transform(np.full((500, 3), np.nan))


def test_frame_level_finds_a_tilted_cameras_bin_as_with_extrinsics(tmp_path):
    """A randomized simulated scan from a camera tilted 28 degrees, saved in the camera frame: read with
    --frame level, the world's up (the truth floor normal) is +z within half a degree and the bin is found with its
    floor level; read with --frame camera the floor stands 28 degrees off. --frame level with --extrinsics is
    refused."""
    pytest.importorskip("pybullet")
    from binseg.io.clouds import T_UP_FROM_CAM
    from binseg.localization import detect_bin
    from binseg.simulation import simulate_scene

    scan = simulate_scene(num_parts=8, workpiece="random", seed=5, resolution=160, scans_per_scene=1, randomize=True,
                          factors={"tilt_deg": 28.0, "scene_kind": "bin"})[0]
    cam_from_world = np.linalg.inv(np.asarray(scan.meta["camera"]["T_world_from_cam"]))
    flat = scan.points.reshape(-1, 3).astype(np.float64)
    np.save(tmp_path / "cam.npy", (flat @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]).astype(np.float32)
            .reshape(scan.points.shape))
    flipped_from_world = T_UP_FROM_CAM[:3, :3] @ cam_from_world[:3, :3]
    off_level = {}
    for frame in ("camera", "level"):
        cloud = read_cloud(tmp_path / "cam.npy", frame=frame)
        assert cloud.organized_shape == scan.points.shape[:2]
        # The world's up in the frame read: the rotation from the world's points to the points read (Kabsch).
        rotation = _rotation_between(flat, cloud.points.astype(np.float64))
        up = rotation @ np.array([0.0, 0.0, 1.0])
        off_level[frame] = float(np.degrees(np.arccos(np.clip(up[2], -1, 1))))
        if frame == "level":
            detection = detect_bin(cloud.points.reshape(scan.points.shape))
            assert detection.kind == "bin" and detection.diagnostics["floor_tilt_deg"] < 1.0
    assert off_level["camera"] == pytest.approx(28.0, abs=0.01) and off_level["level"] < 0.5
    assert np.degrees(np.arccos(np.clip((flipped_from_world @ [0, 0, 1.0])[2], -1, 1))) == pytest.approx(28.0, abs=0.01)
    with pytest.raises(InputError, match="not both"):
        read_cloud(tmp_path / "cam.npy", frame="level", extrinsics=np.eye(4))


def _rotation_between(world: np.ndarray, read: np.ndarray) -> np.ndarray:
    """The rotation R of read = R world + t, from the two clouds' finite rows (Kabsch, scipy)."""
    from scipy.spatial.transform import Rotation

    finite = np.isfinite(world).all(axis=1) & np.isfinite(read).all(axis=1)
    a, b = world[finite] - world[finite].mean(axis=0), read[finite] - read[finite].mean(axis=0)
    return Rotation.align_vectors(b, a)[0].as_matrix()


def test_looks_like_camera_frame_tells_a_camera_frame_cloud_from_a_z_up_one(tmp_path, capsys):
    """An organized cloud made from a depth image with intrinsics is in its camera's frame, and so is one whose
    rays bend with a lens's distortion (k1 = -0.3, k2 = 0.1, tangential 0.001: cv2.undistortPoints), or the frame
    turned by 5 degrees about the optical centre (a camera turned); the same points turned z up (flipped, moved 2 m
    up) are not, nor moved 5 cm sideways and 1 m on; a flat wall too little deep says nothing. The CLI notes it on
    stderr when such a cloud is read as z up, and not when --frame level reads it."""
    from binseg.io.camera import looks_like_camera_frame
    from binseg.io.clouds import T_UP_FROM_CAM
    from scipy.spatial.transform import Rotation

    rows, cols = np.mgrid[0:60, 0:80]
    depth = 1.5 + 0.2 * ((rows - 30) ** 2 + (cols - 40) ** 2 < 300)  # a floor with a 20 cm deep pit
    intrinsics = Intrinsics(fx=70.0, fy=70.0, cx=39.5, cy=29.5)
    cloud = depth_to_points(depth.astype(np.float32), intrinsics).reshape(60, 80, 3)
    cloud[5, 5] = np.nan
    assert looks_like_camera_frame(cloud)
    up = cloud.reshape(-1, 3) @ T_UP_FROM_CAM[:3, :3].T + [0.0, 0.0, 2.0]
    assert not looks_like_camera_frame(up.reshape(60, 80, 3))
    turned = cloud.reshape(-1, 3) @ Rotation.from_euler("x", 5, degrees=True).as_matrix().T
    assert looks_like_camera_frame(turned.reshape(60, 80, 3))
    assert not looks_like_camera_frame((cloud.reshape(-1, 3) + [0.05, 0.0, 1.0]).reshape(60, 80, 3))
    lens = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
    pixels = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)[:, None]
    rays = cv2.undistortPoints(pixels, lens, np.array([-0.3, 0.1, 0.001, -0.001]))[:, 0]
    bent = np.column_stack([rays * depth.reshape(-1, 1), depth.reshape(-1)]).reshape(60, 80, 3)
    assert np.ptp(bent[:, 0, 0] / bent[:, 0, 2]) > 0.01  # not a pinhole's: x / z varies down one column
    assert looks_like_camera_frame(bent)
    assert not looks_like_camera_frame((bent.reshape(-1, 3) @ T_UP_FROM_CAM[:3, :3].T + [0, 0, 2.0]).reshape(60, 80, 3))
    assert not looks_like_camera_frame(depth_to_points(np.full((60, 80), 1.5, np.float32), intrinsics).reshape(60, 80, 3))
    np.save(tmp_path / "cam.npy", cloud)
    _check_camera_frame_reading(tmp_path, capsys, evidence="the pixel grid")


def _check_camera_frame_reading(tmp_path, capsys, *, evidence: str) -> None:
    """`binseg project` on tmp_path/cam.npy, a camera-frame cloud: --frame auto notes it (naming the evidence) and
    reads it as --frame level does (the same frame); --frame world notes it and leaves the floor where the camera
    is; --frame level says nothing."""
    from binseg.cli import main

    for frame, noted in (("auto", "read as --frame level"), ("world", "as --frame world asks"), ("level", None)):
        assert main(["project", str(tmp_path / "cam.npy"), "--frame", frame, "--pixel-size", "5", "--frame-size", "64",
                     "--out", str(tmp_path / frame)]) == 0
        err = capsys.readouterr().err
        assert ("looks like a camera-frame cloud" in err) == (noted is not None)
        assert noted is None or (noted in err and evidence in err)
    auto, level, world = (np.load(tmp_path / frame / "frame.npy") for frame in ("auto", "level", "world"))
    np.testing.assert_array_equal(auto, level)
    assert not np.array_equal(auto, world)


def test_looks_like_pinhole_rays_tells_an_unorganized_camera_frame_cloud(tmp_path, capsys):
    """The pit cloud of the test above as a PLY export has it: missing pixels dropped (a third of them at random,
    and two whole columns), the rest shuffled. Its points still lie on the camera's pixel rays, x/z = (u - cx) / fx:
    is_camera_frame says so, and says no to the same points turned by half a degree, moved z up, or resampled (a
    random cloud of the same extent). The CLI reads it under --frame auto as --frame level reads it, with a note."""
    from binseg.io.camera import is_camera_frame, looks_like_pinhole_rays
    from binseg.io.clouds import T_UP_FROM_CAM
    from scipy.spatial.transform import Rotation

    rows, cols = np.mgrid[0:60, 0:80]
    depth = 1.5 + 0.2 * ((rows - 30) ** 2 + (cols - 40) ** 2 < 300)
    depth[:, [10, 11, 50]] = 0.0  # no returns: gaps of two and three pitches between the columns left
    cloud = depth_to_points(depth.astype(np.float32), Intrinsics(fx=70.0, fy=70.0, cx=39.5, cy=29.5))
    rng = np.random.default_rng(3)
    kept = cloud[np.isfinite(cloud).all(axis=1) & (rng.random(len(cloud)) > 0.33)]
    kept = kept[rng.permutation(len(kept))]
    assert len(kept) > 2500 and looks_like_pinhole_rays(kept) and is_camera_frame(kept)
    assert is_camera_frame(kept[None])  # one row, as an unorganized PointCloud2 gives it
    turned = kept.astype(np.float64) @ Rotation.from_euler("y", 0.5, degrees=True).as_matrix().T
    assert not looks_like_pinhole_rays(turned)
    assert not looks_like_pinhole_rays(kept @ T_UP_FROM_CAM[:3, :3].T + [0.0, 0.0, 2.0])
    resampled = rng.uniform(kept.min(axis=0), kept.max(axis=0), kept.shape)
    assert not looks_like_pinhole_rays(resampled)
    np.save(tmp_path / "cam.npy", kept)
    _check_camera_frame_reading(tmp_path, capsys, evidence="pixel rays")


def test_level_transform_takes_the_support_under_a_larger_tilted_face():
    """A part's face tilted 25 degrees, twice as many points as the table under it: the table is levelled (the
    face has the table below its plane, the table has nothing below it), within 0.1 degree."""
    from scipy.spatial.transform import Rotation

    from binseg.io.camera import level_transform

    rng = np.random.default_rng(1)
    table = np.column_stack([rng.uniform(-0.5, 0.5, (4000, 2)), rng.normal(-1.5, 0.002, 4000)])
    face = np.column_stack([rng.uniform(-0.3, 0.3, (8000, 2)), rng.normal(0.0, 0.002, 8000)])
    face = face @ Rotation.from_euler("y", 25, degrees=True).as_matrix().T + [0.0, 0.0, -1.3]
    camera = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    transform = level_transform(np.concatenate([table, face]) @ camera.T)
    normal = transform[:3, :3] @ camera @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(normal[2], -1, 1))) < 0.1


def test_binseg_level_writes_extrinsics_that_level_the_cell(tmp_path, capsys):
    """`binseg level SCAN --out T.json` on a simulated scan from a camera tilted 28 degrees (its own frame): the
    file is read by --extrinsics, the world's up in the frame it gives is within half a degree of +z, it reports
    the camera's tilt, and projecting with it works."""
    pytest.importorskip("pybullet")
    from binseg.cli import main
    from binseg.simulation import simulate_scene

    scan = simulate_scene(num_parts=8, workpiece="random", seed=5, resolution=160, scans_per_scene=1, randomize=True,
                          factors={"tilt_deg": 28.0, "scene_kind": "bin"})[0]
    world_from_cam = np.asarray(scan.meta["camera"]["T_world_from_cam"])
    cam_from_world = np.linalg.inv(world_from_cam)
    flat = scan.points.reshape(-1, 3).astype(np.float64)
    np.save(tmp_path / "cam.npy", (flat @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]).astype(np.float32)
            .reshape(scan.points.shape))
    assert main(["level", str(tmp_path / "cam.npy"), "--out", str(tmp_path / "T.json")]) == 0
    assert "28." in capsys.readouterr().out
    levelled = read_extrinsics(tmp_path / "T.json")
    up = levelled[:3, :3] @ cam_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])   # the world's up, in the new frame
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.5
    assert main(["project", str(tmp_path / "cam.npy"), "--extrinsics", str(tmp_path / "T.json"), "--pixel-size", "5",
                 "--frame-size", "128", "--out", str(tmp_path / "proj")]) == 0
