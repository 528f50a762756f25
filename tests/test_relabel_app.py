"""The label editor's server through its HTTP API (FastAPI's TestClient): loading, saving, stale tabs,
path checks, bad input; and `binseg label-editor` itself (port in use, not a dataset, a live server)."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import urllib.request

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.autolabel.files import label_map_path, read_label_map
from binseg.cli import main
from binseg.io.layout import read_scan, scan_dir, write_dataset_info, write_scan, Scan
from binseg.projection import cloud_to_depth
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, WORKPIECE

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
from fastapi.testclient import TestClient  # noqa: E402

from binseg.relabel.app import bind_socket, create_app, EditorServer, TOKEN_HEADER  # noqa: E402

#: The port the TestClient's requests name in their Host header (no socket is opened for it).
PORT = 8765

#: A falsely labelled floor patch and a real 4 mm plate, metres (x_min, x_max, y_min, y_max).
FALSE_PATCH = (-0.012, -0.004, -0.006, 0.002)
PLATE = (0.004, 0.014, 0.0, 0.008)


def _inside(points, box):
    return ((points[:, 0] >= box[0]) & (points[:, 0] <= box[1]) & (points[:, 1] >= box[2])
            & (points[:, 1] <= box[3]))


def make_dataset(folder, num_scans=2):
    """A tiny dataset: an empty toy bin with a real plate (labelled right) and a floor patch labelled
    workpiece by mistake, in every scan (label_source auto)."""
    write_dataset_info(folder, {"name": "toy", "source": "real"})
    for scan_id in range(num_scans):
        cloud = make_toy_scene(seed=20 + scan_id, bin_size=(0.06, 0.05), num_parts=0, dropout=0.05)
        points = cloud.points.copy()
        plate = _inside(points, PLATE)
        points[plate, 2] += 0.004
        labels = np.where(plate | _inside(points, FALSE_PATCH), WORKPIECE, BACKGROUND).astype(np.uint8)
        write_scan(folder, scan_id, Scan(points=points, labels=labels, meta={"label_source": "auto", "source": "real"}))
    return folder


def decode(record):
    return np.frombuffer(base64.b64decode(record["labels"]), np.uint8).reshape(record["rows"], record["cols"])


def patch_cells(grid):
    """(rows, cols) corner cells of FALSE_PATCH on the map's grid."""
    flat = grid.cells_of(np.array([[FALSE_PATCH[0], FALSE_PATCH[2]], [FALSE_PATCH[1], FALSE_PATCH[3]]]))
    return [int(flat[0] // grid.shape[1]), int(flat[1] // grid.shape[1])], [int(flat[0] % grid.shape[1]),
                                                                          int(flat[1] % grid.shape[1])]


@pytest.fixture
def dataset(tmp_path):
    return make_dataset(tmp_path / "data")


@pytest.fixture
def client(dataset):
    app = create_app(dataset, port=PORT)
    return TestClient(app, base_url=f"http://127.0.0.1:{PORT}", headers={TOKEN_HEADER: app.state.token})


def page_token(html: str) -> str:
    """The token the served page hands to its script."""
    import re

    return re.search(r'<meta name="binseg-token" content="([^"]+)">', html).group(1)


def test_page_and_dataset_summary(client):
    page = client.get("/")
    assert page.status_code == 200 and "label editor" in page.text
    assert client.get("/static/editor.js").status_code == 200
    summary = client.get("/api/dataset").json()
    assert summary["num_scans"] == 2 and summary["num_reviewed"] == 0
    assert [s["name"] for s in summary["scans"]] == ["000000", "000001"]


def test_scan_view_is_the_labelled_depth_map(client, dataset):
    record = client.get("/api/scans/000000").json()
    store = client.app.state.store
    view = store.view("000000")
    assert (record["rows"], record["cols"]) == view.grid.shape and record["pixel_size_mm"] == 1.0
    cells = decode(record)
    # The falsely labelled patch and the plate show as workpiece, the rest of the floor as background.
    depth_map = cloud_to_depth(view.scan.flat_points, view.grid)
    winners = depth_map.winner[depth_map.winner >= 0]
    np.testing.assert_array_equal(cells[depth_map.winner >= 0], view.scan.flat_labels[winners])
    assert record["revision"] == 0 and record["label_source"] == "auto" and record["map_source"] == "labels"
    png = client.get("/api/scans/000000/depth.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"


def test_save_maps_the_correction_to_points_and_keeps_the_automatic_labels(client, dataset):
    grid = client.app.state.store.view("000000").grid
    before = read_scan(scan_dir(dataset, 0))
    rows, cols = patch_cells(grid)
    response = client.post("/api/scans/000000/labels", json={"revision": 0, "operations": [
        {"tool": "rectangle", "rows": rows, "cols": cols, "label": BACKGROUND}]})
    assert response.status_code == 200, response.text
    saved = response.json()
    assert saved["revision"] == 1 and saved["label_source"] == "manual" and saved["num_reviewed"] == 1
    after = read_scan(scan_dir(dataset, 0))
    points = after.flat_points
    assert after.meta["label_source"] == "manual" and after.meta["reviewed"] is True
    assert after.meta["label_source_before_manual"] == "auto" and after.meta["manual_edits"] == 1
    assert (after.flat_labels[_inside(points, FALSE_PATCH)] == BACKGROUND).all()
    assert (after.flat_labels[_inside(points, PLATE)] == WORKPIECE).all()
    changed = after.flat_labels != before.flat_labels
    assert changed.sum() == _inside(points, FALSE_PATCH).sum()
    automatic = read_label_map(label_map_path(scan_dir(dataset, 0), "auto"))
    manual = read_label_map(label_map_path(scan_dir(dataset, 0), "manual"))
    np.testing.assert_array_equal(automatic.point_labels, before.flat_labels)
    np.testing.assert_array_equal(manual.point_labels, after.flat_labels)
    assert (manual.cells[rows[0]:rows[1] + 1, cols[0]:cols[1] + 1] == BACKGROUND).all()
    assert (automatic.cells[rows[0]:rows[1] + 1, cols[0]:cols[1] + 1] == WORKPIECE).any()
    np.testing.assert_array_equal(decode(saved), manual.cells)
    # Reloading shows the corrected map; a second save keeps the first automatic map.
    assert client.get("/api/scans/000000").json()["map_source"] == "manual"
    again = client.post("/api/scans/000000/labels", json={"revision": 1, "operations": []})
    assert again.status_code == 200 and again.json()["revision"] == 2
    np.testing.assert_array_equal(read_label_map(label_map_path(scan_dir(dataset, 0), "auto")).cells, automatic.cells)


def test_a_stale_tab_cannot_overwrite(client, dataset):
    assert client.post("/api/scans/000001/labels", json={"revision": 0, "operations": []}).status_code == 200
    before = (scan_dir(dataset, 1) / "cloud.npz").read_bytes()
    stale = client.post("/api/scans/000001/labels", json={"revision": 0, "operations": [
        {"tool": "brush", "points": [[5, 5]], "radius": 3, "label": WORKPIECE}]})
    assert stale.status_code == 409 and "saved elsewhere" in stale.json()["detail"]
    assert (scan_dir(dataset, 1) / "cloud.npz").read_bytes() == before


def test_paths_outside_the_dataset_are_refused(client, dataset, tmp_path):
    outside = tmp_path / "outside"
    write_scan(outside, 0, Scan(points=np.zeros((4, 3), np.float32), labels=np.ones(4, np.uint8), meta={}))
    secret = scan_dir(outside, 0)
    os.symlink(secret, scan_dir(dataset, 7))  # a scan folder that leads out of the dataset
    before = {p.name: p.read_bytes() for p in secret.iterdir()}
    for name in ("..%2F..%2Foutside%2Fscans%2F000000", "..%2F..%2F..%2Fetc%2Fpasswd", "000007", "%2Fetc%2Fpasswd",
                 "0000000", "abc"):
        assert client.get(f"/api/scans/{name}").status_code == 404, name
        assert client.get(f"/api/scans/{name}/depth.png").status_code == 404, name
        response = client.post(f"/api/scans/{name}/labels", json={"revision": 0, "operations": []})
        assert response.status_code == 404, name
    assert client.get("/static/..%2F..%2F__init__.py").status_code == 404
    assert client.get("/api/scans/000000/../../../../etc/passwd").status_code == 404
    assert {p.name: p.read_bytes() for p in secret.iterdir()} == before
    assert "000007" not in [s["name"] for s in client.get("/api/dataset").json()["scans"]]


def test_bad_requests(client, dataset):
    before = (scan_dir(dataset, 0) / "scan.json").read_text()
    for body, match in (({"revision": "0", "operations": []}, "revision must be an integer"),
                        ({"revision": 0, "operations": [{"tool": "lasso"}]}, "operation 0 must have a tool"),
                        ({"revision": 0}, "operations must be a list")):
        response = client.post("/api/scans/000000/labels", json=body)
        assert response.status_code == 422 and match in response.json()["detail"], response.text
    assert client.post("/api/scans/000000/labels", content=b"not json",
                       headers={"Content-Type": "application/json"}).status_code == 422
    assert (scan_dir(dataset, 0) / "scan.json").read_text() == before
    assert not label_map_path(scan_dir(dataset, 0), "manual").exists()


def test_not_a_dataset(tmp_path, capsys):
    with pytest.raises(InputError, match="is not a binseg dataset: it has no dataset.json"):
        create_app(tmp_path)
    with pytest.raises(InputError, match="must be a binseg dataset folder, got .*nope, which is not a folder"):
        create_app(tmp_path / "nope")
    write_dataset_info(tmp_path, {"name": "empty"})
    with pytest.raises(InputError, match="must hold at least one complete scan"):
        create_app(tmp_path)
    assert main(["label-editor", str(tmp_path / "nope"), "--no-browser"]) == 2
    assert "label-editor: error: DIR must be a binseg dataset folder" in capsys.readouterr().err


def test_port_in_use(dataset, capsys):
    taken = bind_socket(0)
    try:
        port = taken.getsockname()[1]
        assert main(["label-editor", str(dataset), "--port", str(port), "--no-browser"]) == 2
        assert f"port {port} on 127.0.0.1 must be free" in capsys.readouterr().err
        assert not label_map_path(scan_dir(dataset, 0), "auto").exists()
    finally:
        taken.close()
    with pytest.raises(InputError, match="port must be in 0..65535"):
        bind_socket(70000)


def test_command_serves_on_localhost_and_opens_the_browser(dataset, monkeypatch, capsys):
    opened = []

    def fake_open(url):
        # The page must already be served when the browser is told to open it; then "press Ctrl+C".
        with urllib.request.urlopen(url, timeout=10) as response:
            token = page_token(response.read().decode())
        request = urllib.request.Request(url + "api/dataset", headers={TOKEN_HEADER: token})
        with urllib.request.urlopen(request, timeout=10) as response:
            opened.append((url, json.loads(response.read())["num_scans"]))
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr("binseg.relabel.app.webbrowser.open", fake_open)
    assert main(["label-editor", str(dataset), "--port", "0"]) == 0
    assert len(opened) == 1 and opened[0][0].startswith("http://127.0.0.1:") and opened[0][1] == 2
    assert "label editor for" in capsys.readouterr().out


def test_editor_server_listens_only_on_loopback(dataset):
    with EditorServer(dataset, port=0) as server:
        host, port = server.socket.getsockname()
        assert host == "127.0.0.1"
        with urllib.request.urlopen(server.url, timeout=10) as response:
            assert response.status == 200
        with socket.socket() as probe:
            probe.settimeout(1)
            non_loopback = socket.gethostbyname(socket.gethostname())
            if not non_loopback.startswith("127."):
                assert probe.connect_ex((non_loopback, port)) != 0


def _unchanged(dataset):
    return (scan_dir(dataset, 0) / "scan.json").read_text(), label_map_path(scan_dir(dataset, 0), "manual").exists()


def test_only_the_editor_address_is_served(client, dataset):
    # DNS rebinding: a page of another site whose name now points at 127.0.0.1 sends its own name as Host.
    for host in ("evil.example", f"evil.example:{PORT}", "127.0.0.1:9999", "localhost", f"127.0.0.2:{PORT}"):
        for path in ("/", "/api/dataset", "/static/editor.js"):
            response = client.get(path, headers={"Host": host})
            assert response.status_code == 403 and "Host must be 127.0.0.1:8765 or localhost:8765" in response.text
            assert client.app.state.token not in response.text
    assert client.get("/api/dataset", headers={"Host": f"localhost:{PORT}"}).status_code == 200


def test_every_api_call_needs_the_token_of_this_launch(dataset):
    app = create_app(dataset, port=PORT)
    other = create_app(dataset, port=PORT)
    assert app.state.token != other.state.token and len(app.state.token) >= 32
    bare = TestClient(app, base_url=f"http://127.0.0.1:{PORT}")
    page = bare.get("/")
    assert page.status_code == 200 and page_token(page.text) == app.state.token
    before = _unchanged(dataset)
    for headers in ({}, {TOKEN_HEADER: other.state.token}, {TOKEN_HEADER: ""}):
        for response in (bare.get("/api/dataset", headers=headers), bare.get("/api/scans/000000/depth.png", headers=headers),
                         bare.post("/api/scans/000000/labels", json={"revision": 0, "operations": []},
                                   headers=headers)):
            assert response.status_code == 403 and "must carry this launch's token" in response.json()["detail"]
    assert _unchanged(dataset) == before
    assert bare.get("/api/dataset", headers={TOKEN_HEADER: page_token(page.text)}).status_code == 200


def test_changes_from_another_origin_are_refused(client, dataset):
    before = _unchanged(dataset)
    body = {"revision": 0, "operations": []}
    for origin in ("http://evil.example", f"http://127.0.0.1:{PORT + 1}", "null"):
        response = client.post("/api/scans/000000/labels", json=body, headers={"Origin": origin})
        assert response.status_code == 403 and "must come from the editor's own page" in response.text
    assert _unchanged(dataset) == before
    assert client.post("/api/scans/000000/labels", json=body,
                       headers={"Origin": f"http://localhost:{PORT}"}).status_code == 200


def test_request_size_and_work_are_bounded(client, dataset):
    from binseg.relabel.app import MAX_BODY_BYTES
    from binseg.relabel.edits import MAX_OPERATIONS

    before = _unchanged(dataset)
    url = "/api/scans/000000/labels"
    response = client.post(url, content=b" " * (MAX_BODY_BYTES + 1), headers={"Content-Type": "application/json"})
    assert response.status_code == 413 and "must be at most 2,097,152 bytes" in response.json()["detail"]

    def chunks():  # no Content-Length: the size would only be known after reading everything
        yield b'{"revision": 0, "operations": []}'

    response = client.post(url, content=chunks(), headers={"Content-Type": "application/json"})
    assert response.status_code == 411 and "Content-Length" in response.json()["detail"]
    rectangle = {"tool": "rectangle", "rows": [0, 1], "cols": [0, 1], "label": 0}
    response = client.post(url, json={"revision": 0, "operations": [rectangle] * (MAX_OPERATIONS + 1)})
    assert response.status_code == 413 and "save more often" in response.json()["detail"]
    assert _unchanged(dataset) == before
    # The largest brush stroke the page may send is cheap now (distance transform): it saves.
    rows, cols = decode(client.get("/api/scans/000000").json()).shape
    points = np.random.default_rng(0).integers(0, (rows, cols), (100_000, 2)).tolist()
    response = client.post(url, json={"revision": 0, "operations": [
        {"tool": "brush", "points": points, "radius": 100, "label": WORKPIECE}]})
    assert response.status_code == 200, response.text
    saved = decode(response.json())
    assert ((saved == WORKPIECE) | (saved == 255)).all()
