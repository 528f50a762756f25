"""Write a simulated dataset (io/layout.py spec): scenes -> scans on disk, resumable, shardable, parallel.

Scan ids are global: scene s holds scans s * scans_per_scene ... (s + 1) * scans_per_scene - 1, and
scene s is simulated from a seed derived from (seed, s) only, so any worker or machine (--shard I/N
takes the scenes with s % N == I) produces the same files, and shards merge by copying folders.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io import layout
from binseg.simulation.bins import resolve_bin
from binseg.simulation.scene import (RANDOMIZED_SCANS_PER_SCENE, SCANS_PER_SCENE, _is_int_in, check_part_fits,
                                    check_scene_options, simulate_scene)
from binseg.simulation.sensor import CAMERA_HEIGHT, RESOLUTION

log = logging.getLogger(__name__)

DATASET_KIND = "binseg-simulation"
#: Scan ids are zero-padded to 6 digits (io/layout.py), so a dataset holds at most a million scans.
MAX_SCANS = 1_000_000
MAX_WORKERS = 1024


def parse_shard(text: str | tuple | None) -> tuple[int, int] | None:
    """'I/N' (0 <= I < N) -> (I, N); None stays None.

    >>> parse_shard("1/4")
    (1, 4)
    """
    if text is None:
        return None
    if isinstance(text, tuple):
        index, count = text
    else:
        try:
            index, count = (int(v) for v in str(text).split("/"))
        except ValueError:
            raise InputError(f"shard must be I/N with integers, e.g. 0/4, got {text!r}")
    if not (count >= 1 and 0 <= index < count):
        raise InputError(f"shard must be I/N with 0 <= I < N, got {index}/{count}")
    return int(index), int(count)


def scene_seed(seed: int, scene: int) -> int:
    """The seed of one scene: independent streams per scene, the same on every machine."""
    return int(np.random.SeedSequence([int(seed), int(scene)]).generate_state(1, dtype=np.uint32)[0])


@dataclass(frozen=True)
class _Job:
    out: str
    scene: int
    scan_ids: tuple
    options: dict


def _check_output_folder(out: Path, settings: dict) -> None:
    """Refuse a folder holding another dataset's files; accept an empty one or one of these settings."""
    if not out.exists():
        return
    if not out.is_dir():
        raise NotADirectoryError(f"--out must be a folder, got a file: {out}")
    info_path = layout.dataset_json_path(out)
    if info_path.is_file():
        info = layout.read_dataset_info(out)
        previous = info.get("simulation")
        if previous is None:
            raise InputError(f"output folder {out} holds another dataset (source {info.get('source')!r}, "
                             "not a simulation); choose a new --out")
        differs = sorted(key for key in set(previous) | set(settings) if previous.get(key) != settings.get(key))
        if differs:
            detail = ", ".join(f"{key}: {previous.get(key)!r} there, {settings.get(key)!r} now" for key in differs)
            raise InputError(f"output folder {out} holds a simulated dataset made with other settings ({detail}); "
                             "choose a new --out, or rerun with the same settings to resume")
        return
    ours = (layout.scans_root(out).name, layout.split_path(out, "train").parent.name)
    foreign = [p.name for p in out.iterdir() if p.name not in ours and not p.name.startswith(".")]
    if foreign:
        raise InputError(f"output folder {out} holds other files ({', '.join(sorted(foreign)[:5])}) and no "
                         "dataset.json; choose an empty or new --out")


def _write_pictures(folder: Path, scan) -> None:
    """depth.png (uint16 camera depth in mm, 0 = no return) and labels.png (0 / 1 / 255) for people."""
    from binseg.pictures import write_png

    camera = scan.meta["camera"]
    pose = np.asarray(camera["T_world_from_cam"])
    local = (scan.points.reshape(-1, 3).astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
    depth_mm = np.nan_to_num(np.round(local[:, 2] * 1000), nan=0).clip(0, 65535).astype(np.uint16)
    write_png(layout.depth_png_path(folder), depth_mm.reshape(scan.points.shape[:2]))
    write_png(layout.labels_png_path(folder), scan.labels)


def _run_job(job: _Job) -> int:
    """Simulate one scene and write its missing scans; returns the number of scans written."""
    out = Path(job.out)
    scans = simulate_scene(seed=scene_seed(job.options["seed"], job.scene),
                           **{k: v for k, v in job.options.items() if k not in ("seed", "pictures")})
    written = 0
    for scan_id, scan in zip(job.scan_ids, scans):
        if layout.is_scan_complete(out, scan_id):
            continue
        scan.meta["scan_id"] = int(scan_id)
        scan.meta["scene"] = int(job.scene)
        scan.meta["dataset_seed"] = int(job.options["seed"])
        if job.options.get("pictures", True):
            _write_pictures(layout.scan_dir(out, scan_id), scan)
        layout.write_scan(out, scan_id, scan)
        written += 1
    return written


def _check_randomized_scene(bin, bin_units, factors: dict, part_model, seed: int) -> None:
    """Plan scene 0 (no physics, no rendering) so that a bin, bin folder or factor combination that cannot
    make a scene is refused before anything is written; each mesh of a bin folder is read once."""
    from binseg.simulation.randomize import MESH_SUFFIXES, _mesh_files, load_mesh_bin, plan_scene
    from binseg.simulation.workpieces import Workpiece

    if bin is not None:
        path = Path(str(bin))
        if path.is_dir():
            for mesh in _mesh_files(path):
                load_mesh_bin(mesh, bin_units or "auto")
        elif path.suffix.lower() in MESH_SUFFIXES:
            load_mesh_bin(path, bin_units or "auto")
        else:
            resolve_bin(str(bin))
    plan = plan_scene(seed=scene_seed(seed, 0), fixed=factors, bin=bin, bin_units=bin_units or "auto")
    if isinstance(part_model, Workpiece):
        check_part_fits(plan.bin, part_model)


def simulate_dataset(out: str | Path, *, num_scans: int, bin: str | None = None, workpiece: str = "plate_holes",
                     noise: str | None = None, seed: int = 0, resolution: int = RESOLUTION,
                     scans_per_scene: int | None = None, num_parts: int | None = None, units: str = "mm",
                     bin_units: str | None = None, camera_height: float = CAMERA_HEIGHT, workers: int = 1,
                     shard: str | tuple | None = None, pictures: bool = True, progress: bool = True,
                     randomize: bool = False, factors: dict | None = None, views_per_fill: int = 1,
                     crop_to_bin: bool = False) -> Path:
    """Simulate num_scans scans into the dataset folder `out` and return it.

    Scans already complete in `out` are skipped (resume); a scan folder without scan.json is redone.
    bin, workpiece : names or mesh files (see simulate_scene; with randomize, bin may be a folder of
    meshes or None for procedural bins); noise : "ideal", "phoxi", ... (None: phoxi, or each sensor's own).
    workers : local processes. shard : "I/N" to write only this machine's part of the dataset.
    scans_per_scene : None: SCANS_PER_SCENE (4), or with randomize RANDOMIZED_SCANS_PER_SCENE (8), since a
        randomized scene's physics is shared by all its scans. pictures : also write depth.png and labels.png.
    randomize, factors, views_per_fill, crop_to_bin : see simulate_scene.
    """
    from binseg.simulation.noise import resolve_noise
    from binseg.simulation.workpieces import Workpiece, resolve_workpiece

    out = Path(out)
    if scans_per_scene is None:
        scans_per_scene = RANDOMIZED_SCANS_PER_SCENE if randomize else SCANS_PER_SCENE
    # Every option is checked, and every name and file resolved, before the first file is written: a refused
    # run leaves the folder as it was, so the corrected rerun is not refused as "other settings".
    if not _is_int_in(num_scans, 1, MAX_SCANS):
        raise InputError(f"number of scans must be an integer in 1..{MAX_SCANS}, got {num_scans!r}")
    if not _is_int_in(workers, 1, MAX_WORKERS):
        raise InputError(f"workers must be an integer in 1..{MAX_WORKERS}, got {workers!r}")
    check_scene_options(resolution=resolution, scans_per_scene=scans_per_scene, views_per_fill=views_per_fill,
                        num_parts=num_parts, seed=seed, camera_height=camera_height, units=units,
                        bin_units=bin_units)
    num_scans, scans_per_scene = int(num_scans), int(scans_per_scene)
    shard = parse_shard(shard)
    part_model = resolve_workpiece(workpiece, units=units)
    if randomize:
        from binseg.simulation.randomize import check_factors

        factors = check_factors(factors)
        _check_randomized_scene(bin, bin_units, factors, part_model, seed)
        noise_record = None if noise is None else resolve_noise(noise).to_json()
    else:
        if factors:
            raise InputError("scene factors need --randomize")
        bin_model = resolve_bin("euro_quarter" if bin is None else bin, units=bin_units or "m")
        noise_record = resolve_noise("phoxi" if noise is None else noise).to_json()
        if isinstance(part_model, Workpiece):
            check_part_fits(bin_model, part_model)
    settings = {"bin": None if bin is None else str(bin), "workpiece": str(workpiece), "noise": noise_record,
                "seed": int(seed), "resolution": int(resolution), "scans_per_scene": int(scans_per_scene),
                "num_parts": None if num_parts is None else int(num_parts), "units": units, "bin_units": bin_units,
                "camera_height": float(camera_height), "randomize": bool(randomize), "factors": dict(factors or {}),
                "views_per_fill": int(views_per_fill), "crop_to_bin": bool(crop_to_bin)}
    _check_output_folder(out, settings)
    out.mkdir(parents=True, exist_ok=True)
    with _lock_and_clean(out):
        _simulate_into(out, settings, num_scans=num_scans, scans_per_scene=scans_per_scene, shard=shard,
                       workers=int(workers), progress=progress,
                       options={"bin": bin, "workpiece": workpiece, "noise": noise, "seed": int(seed),
                                "resolution": int(resolution), "scans_per_scene": scans_per_scene,
                                "num_parts": num_parts, "units": units, "bin_units": bin_units,
                                "camera_height": float(camera_height), "pictures": pictures,
                                "randomize": bool(randomize), "factors": dict(factors or {}),
                                "views_per_fill": int(views_per_fill), "crop_to_bin": bool(crop_to_bin)})
    return out


#: binseg.io.atomic's temp names: ".<target name>.<12 hex digits>.tmp" beside the target.
_TEMP_NAME = re.compile(r"\..+\.[0-9a-f]{12}\.tmp")


def _remove_stale_temp_files(out: Path) -> None:
    """Delete temp files that a killed run left in this dataset (only binseg's temp names, only in the
    dataset folder and its scan folders; symlinks are never followed)."""
    folders = [out, layout.scans_root(out)]
    if layout.scans_root(out).is_dir() and not layout.scans_root(out).is_symlink():
        folders += [p for p in layout.scans_root(out).iterdir() if p.is_dir() and not p.is_symlink()]
    removed = 0
    for folder in folders:
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if _TEMP_NAME.fullmatch(path.name) and path.is_file() and not path.is_symlink():
                path.unlink(missing_ok=True)
                removed += 1
    if removed:
        log.info("removed %d temp file%s left by an interrupted run", removed, "" if removed == 1 else "s")


@contextlib.contextmanager
def _lock_and_clean(out: Path):
    """Hold a shared lock on the dataset folder while writing into it; remove stale temp files first.

    A temp file is stale only when no other process writes into the folder (shards may share one), so the
    cleanup runs under the exclusive lock, and is skipped while another simulate holds the folder. Without
    flock (Windows) there is no other run to ask, and the cleanup always runs."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        _remove_stale_temp_files(out)
        yield
        return
    descriptor = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
            _remove_stale_temp_files(out)
        except BlockingIOError:
            log.info("another simulate is writing into %s: its temp files are left alone", out)
        # Shared from here on: other shards may join, and none of them may clean up under this run.
        fcntl.flock(descriptor, fcntl.LOCK_SH)
        yield
    finally:
        os.close(descriptor)


def _simulate_into(out: Path, settings: dict, *, num_scans: int, scans_per_scene: int, shard, workers: int,
                   progress: bool, options: dict) -> None:
    from binseg import __version__

    # write_dataset_info adds the semantic classes (types.SEMANTIC_CLASSES), as for every dataset.
    layout.write_dataset_info(out, {"name": out.name, "source": "sim", "kind": DATASET_KIND,
                                    "simulation": settings, "binseg_version": __version__,
                                    "scan_ids": "scene s holds scans s*scans_per_scene ... (s+1)*scans_per_scene-1"})
    jobs = []
    for scene in range(math.ceil(num_scans / scans_per_scene)):
        if shard is not None and scene % shard[1] != shard[0]:
            continue
        ids = tuple(range(scene * scans_per_scene, min((scene + 1) * scans_per_scene, num_scans)))
        if all(layout.is_scan_complete(out, i) for i in ids):
            continue
        jobs.append(_Job(str(out), scene, ids, options))
    total = sum(sum(not layout.is_scan_complete(out, i) for i in job.scan_ids) for job in jobs)
    log.info("simulating %d scans in %d scenes (%s)", total, len(jobs),
             "nothing to do" if not jobs else f"{workers} worker{'s' if workers > 1 else ''}")
    _run_jobs(jobs, total, workers=workers, progress=progress)


def _run_jobs(jobs: list[_Job], total: int, *, workers: int, progress: bool) -> None:
    from tqdm import tqdm

    with tqdm(total=total, unit="scan", disable=not progress or not jobs, desc="simulate") as bar:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                bar.update(_run_job(job))
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: Open3D and pybullet keep threads and state that a forked child must not inherit.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                                 initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(_run_job, job) for job in jobs]
            for future in as_completed(futures):
                bar.update(future.result())


def _init_worker(parent_pid: int) -> None:
    # One thread per worker process: the workers are the parallelism.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _die_with_parent(parent_pid)


#: prctl option from <linux/prctl.h>: deliver a signal to this process when its parent dies.
_PR_SET_PDEATHSIG = 1
#: Seconds between the watchdog's looks at the parent.
_PARENT_POLL_S = 0.5


def _die_with_parent(parent_pid: int) -> None:
    """End this worker when the simulate process that started it dies, even by kill -9 (which runs no
    cleanup in the parent): a worker left alone would go on simulating and writing into the dataset.

    Linux: the kernel sends SIGKILL at the parent's death (prctl PR_SET_PDEATHSIG). Everywhere, a daemon
    thread also watches the parent pid, as a fallback where prctl is missing or the signal was lost."""
    import signal
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no usable libc; the watchdog remains
            pass
    # The parent may have died before prctl took effect: then this process was already adopted.
    if not _is_parent_alive(parent_pid):
        os._exit(1)

    def watch() -> None:
        while _is_parent_alive(parent_pid):
            time.sleep(_PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="binseg-parent-watchdog", daemon=True).start()


def _is_parent_alive(parent_pid: int) -> bool:
    if os.name == "posix":
        # An orphan is adopted by init or a subreaper, so a changed parent pid means the parent died.
        return os.getppid() == parent_pid
    try:  # pragma: no cover - Windows: the parent pid never changes, ask whether the process exists
        import psutil
    except ImportError:  # pragma: no cover
        return True
    return psutil.pid_exists(parent_pid)  # pragma: no cover
