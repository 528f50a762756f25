"""The label editor's web server (FastAPI on 127.0.0.1): the page in static/, a small JSON API over
DatasetStore, and nothing else. All work on arrays happens in edits.py and store.py.

    GET  /                              the page
    GET  /api/dataset                   {"name", "num_scans", "num_reviewed", "scans": [{"name", ...}]}
    GET  /api/scans/{name}              the scan's label map (base64 uint8, row 0 = lowest y) and metadata
    GET  /api/scans/{name}/depth.png    grey depth picture of the map (row 0 = lowest y)
    POST /api/scans/{name}/labels       {"revision": int, "operations": [...]} -> saved scan (409 if stale)

Only this machine's browser, on the page this launch served, may use it: every request must name the server
by 127.0.0.1:PORT or localhost:PORT in Host (a site that rebinds its own name to 127.0.0.1 sends its name);
POSTs from a page must come from that origin; every /api call must carry the launch's random token, which
only the served page holds; a body is at most MAX_BODY_BYTES and an edit log at most edits.MAX_EDIT_WORK.
"""

from __future__ import annotations

import base64
import errno
import logging
import secrets
import socket
import threading
import webbrowser
from pathlib import Path

from binseg._checks import InputError

logger = logging.getLogger(__name__)

HOST = "127.0.0.1"
DEFAULT_PORT = 8765
STATIC = Path(__file__).with_name("static")
#: The header that carries the per-launch token, and where index.html receives it.
TOKEN_HEADER = "X-Binseg-Token"
TOKEN_PLACEHOLDER = "__BINSEG_TOKEN__"
#: Largest request body: an edit log of some 150,000 brush points.
MAX_BODY_BYTES = 2 * 1024 * 1024


def _view_json(view, store) -> dict:
    import numpy as np

    summary = store.summary()
    names = [scan["name"] for scan in summary["scans"]]
    rows, cols = view.grid.shape
    return {"name": view.name, "index": names.index(view.name) if view.name in names else -1,
            "num_scans": summary["num_scans"], "num_reviewed": summary["num_reviewed"],
            "rows": rows, "cols": cols, "pixel_size_mm": view.grid.pixel_size * 1000,
            "revision": view.revision, "label_source": view.scan.meta.get("label_source"),
            "reviewed": bool(view.scan.meta.get("reviewed", False)), "map_source": view.map_source,
            "num_points": int((view.point_cell >= 0).sum()),
            "labels": base64.b64encode(np.ascontiguousarray(view.cells, dtype=np.uint8).tobytes()).decode()}


def _refusal(headers, *, method: str, path: str, port: int, token: str) -> tuple[int, str] | None:
    """(status, reason) when a request must be refused before any route runs, else None."""
    hosts = {f"{HOST}:{port}", f"localhost:{port}"}
    host = headers.get("host", "")
    if host not in hosts:
        return 403, (f"Host must be {HOST}:{port} or localhost:{port}, got {host[:80]!r}; open the address the "
                     "label editor printed")
    origin = headers.get("origin")
    if method not in ("GET", "HEAD") and origin is not None and origin not in {f"http://{h}" for h in hosts}:
        return 403, f"requests that change labels must come from the editor's own page, got origin {origin[:80]!r}"
    if path.startswith("/api/") and not secrets.compare_digest(headers.get(TOKEN_HEADER.lower(), "").encode(),
                                                               token.encode()):
        return 403, (f"the {TOKEN_HEADER} header must carry this launch's token; reload the page at the address "
                     "the label editor printed")
    if method not in ("GET", "HEAD"):
        length = headers.get("content-length")
        if length is None or not length.isdigit():
            return 411, "a request body must have a Content-Length"
        if int(length) > MAX_BODY_BYTES:
            return 413, (f"a request body must be at most {MAX_BODY_BYTES:,} bytes, got {int(length):,}; save "
                         "more often")
    return None


def create_app(dataset: Path, *, port: int = 0, token: str | None = None):
    """The FastAPI application serving one dataset folder (raises InputError if it is not a dataset).

    port : the port it is served on, the only one accepted in the Host header.
    token : the secret every /api request must carry in TOKEN_HEADER (default: a new random one, in
        app.state.token); the served index.html holds it.
    """
    from fastapi import Body, FastAPI, HTTPException, Request
    from fastapi.responses import HTMLResponse, JSONResponse, Response
    from fastapi.staticfiles import StaticFiles

    from binseg.pictures import encode_png, gray_depth
    from binseg.relabel.edits import EditTooLarge
    from binseg.relabel.store import DatasetStore, ScanNotFound, StaleRevision

    store = DatasetStore(dataset)
    token = token or secrets.token_urlsafe(32)
    app = FastAPI(title="binseg label editor", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.store, app.state.token, app.state.port = store, token, port
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    page = (STATIC / "index.html").read_text().replace(TOKEN_PLACEHOLDER, token)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        refusal = _refusal(request.headers, method=request.method, path=request.url.path, port=app.state.port,
                           token=token)
        if refusal is not None:
            logger.warning("refused %s %s: %s", request.method, request.url.path, refusal[1])
            return JSONResponse({"detail": refusal[1]}, status_code=refusal[0])
        return await call_next(request)

    def view_or_error(name: str):
        try:
            return store.view(name)
        except ScanNotFound as error:
            raise HTTPException(status_code=404, detail=str(error))
        except InputError as error:
            raise HTTPException(status_code=422, detail=str(error))

    @app.get("/")
    def index():
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    @app.get("/api/dataset")
    def dataset_summary():
        return store.summary()

    @app.get("/api/scans/{name}")
    def scan(name: str):
        return _view_json(view_or_error(name), store)

    @app.get("/api/scans/{name}/depth.png")
    def depth_png(name: str):
        view = view_or_error(name)
        return Response(encode_png(gray_depth(view.depth, flip_y=False)), media_type="image/png",
                        headers={"Cache-Control": "no-store"})

    @app.post("/api/scans/{name}/labels")
    def save(name: str, body: dict = Body(...)):
        revision = body.get("revision")
        if isinstance(revision, bool) or not isinstance(revision, int):
            raise HTTPException(status_code=422, detail=f"revision must be an integer, got {revision!r}")
        try:
            view = store.save(name, revision=revision, operations=body.get("operations"))
        except ScanNotFound as error:
            raise HTTPException(status_code=404, detail=str(error))
        except StaleRevision as error:
            raise HTTPException(status_code=409, detail=str(error))
        except EditTooLarge as error:
            raise HTTPException(status_code=413, detail=str(error))
        except InputError as error:
            raise HTTPException(status_code=422, detail=str(error))
        logger.info("saved scan %s (revision %d)", name, view.revision)
        return _view_json(view, store)

    return app


def bind_socket(port: int) -> socket.socket:
    """A listening socket on 127.0.0.1:port (0 = any free port); InputError if the port is taken."""
    if isinstance(port, bool) or not 0 <= int(port) <= 65535:
        raise InputError(f"port must be in 0..65535, got {port!r}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.bind((HOST, int(port)))
    except OSError as error:
        sock.close()
        if error.errno in (errno.EADDRINUSE, errno.EACCES):
            raise InputError(f"port {port} on {HOST} must be free, got: {error.strerror}; another label editor "
                             "may be running there; pass --port N (or --port 0 for any free port)")
        raise
    sock.listen(128)
    return sock


class EditorServer:
    """uvicorn serving create_app(dataset) on an already bound socket, in the foreground (run) or in a
    background thread (start/stop, for tests)."""

    def __init__(self, dataset: Path, *, port: int = DEFAULT_PORT):
        import uvicorn

        self.socket = bind_socket(port)
        self.port = self.socket.getsockname()[1]
        try:
            self.app = create_app(dataset, port=self.port)
        except BaseException:
            self.socket.close()
            raise
        self.url = f"http://{HOST}:{self.port}/"
        config = uvicorn.Config(self.app, log_level="warning", access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None

    def run(self, *, on_started=None) -> None:
        if on_started is not None:
            threading.Thread(target=self._call_when_started, args=(on_started,), daemon=True).start()
        try:
            self.server.run(sockets=[self.socket])
        finally:
            self.socket.close()

    def _call_when_started(self, callback) -> None:
        import time

        for _ in range(200):
            if self.server.started:
                callback(self.url)
                return
            time.sleep(0.05)

    def start(self) -> "EditorServer":
        import time

        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]}, daemon=True)
        self._thread.start()
        for _ in range(400):
            if self.server.started:
                return self
            time.sleep(0.025)
        raise RuntimeError("the label editor did not start within 10 s")

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.socket.close()

    def __enter__(self) -> "EditorServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def run_editor(dataset: Path, *, port: int = DEFAULT_PORT, open_browser: bool = True) -> int:
    """Serve the editor until Ctrl+C; opens the page in the user's browser unless open_browser is False."""
    server = EditorServer(dataset, port=port)

    def announce(url: str) -> None:
        print(f"label editor for {dataset} at {url} (Ctrl+C to stop)", flush=True)
        if open_browser:
            webbrowser.open(url)

    try:
        server.run(on_started=announce)
    except KeyboardInterrupt:
        # uvicorn shuts down cleanly on Ctrl+C and then re-raises it: stopping the editor is no error.
        pass
    print("label editor stopped; every saved label is on disk", flush=True)
    return 0
