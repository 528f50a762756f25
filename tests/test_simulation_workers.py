"""simulate --workers: the worker processes die with their parent (a kill -9 leaves nothing running)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("open3d")
psutil = pytest.importorskip("psutil")

SRC = Path(__file__).resolve().parents[1] / "src"


def _workers(parent: int) -> list[int]:
    """Pids of the pool's worker processes (spawned children running spawn_main, not the resource tracker)."""
    try:
        children = psutil.Process(parent).children()
    except psutil.NoSuchProcess:
        return []
    found = []
    for child in children:
        try:
            command = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in command and "resource_tracker" not in command:
            found.append(child.pid)
    return found


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.mark.skipif(sys.platform != "linux", reason="kill -9 and process trees as on Linux")
def test_kill_9_of_simulate_takes_its_workers_down(tmp_path):
    out = tmp_path / "data"
    # Scenes of several seconds each, so that without the fix the workers would go on writing after the kill.
    argv = [sys.executable, "-m", "binseg.cli", "simulate", "--out", str(out), "--scans", "40", "--workers", "2",
            "--scans-per-scene", "4", "--bin", "euro_eighth", "--workpiece", "washer", "--parts", "30",
            "--resolution", "96", "--no-pictures"]
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    parent = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        deadline = time.monotonic() + 90
        while len(workers) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.2)
            workers = _workers(parent.pid)
        assert len(workers) == 2, "the two workers did not start"
        time.sleep(2.0)   # let them import and take a scene each
        assert all(_alive(pid) for pid in workers)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        survivors = [pid for pid in workers if _alive(pid)]
        assert survivors == [], f"workers {survivors} outlived their parent"
    finally:
        if parent.poll() is None:
            workers = workers or _workers(parent.pid)
            parent.kill()
            parent.wait(timeout=10)
        for pid in workers:   # only this test's own processes, by pid
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_two_workers_write_the_same_files_as_one(tmp_path):
    from binseg.simulation import simulate_dataset

    options = dict(num_scans=2, bin="euro_eighth", workpiece="washer", noise="phoxi", seed=5, resolution=24,
                   scans_per_scene=1, num_parts=2, progress=False, pictures=False)

    def scan_files(root):
        return {p.relative_to(root): p.read_bytes() for p in sorted((root / "scans").rglob("*")) if p.is_file()}

    one = simulate_dataset(tmp_path / "one", workers=1, **options)
    two = simulate_dataset(tmp_path / "two", workers=2, **options)
    assert len(scan_files(one)) == 4 and scan_files(one) == scan_files(two)
