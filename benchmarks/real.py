"""The shipped model on real scans, full view, no box given: point IoU against the scans' own masks.

    .venv/bin/python benchmarks/real.py [--model M] [--data ../shared/real/phoxi] [--backend torch|onnx] [--track]
        [--no-refine-edges] [--frame camera|level|auto] [--turn DEG]

Every scan of --data (a binseg dataset or a PhoXi example folder) is segmented exactly as `binseg segment`
would, on all of its points. The figures are on points with a label (the mask's missing-depth pixels are
left out), so they are what pose estimation sees. Prints one markdown row per scan and the mean over scans.
The PhoXi scans are a development set: nothing in binseg is fitted to them.
By default each scan gets its own bin detection; --track segments them in order with one Segmenter that tracks
the bin (binseg.localization.track), as a cell that scans one bin again and again would.
--frame camera|level: the scans as a cell without extrinsics would read them: each scan's points taken back to its
camera's frame (the scan's own T_world_from_cam, inverted), then read as `--frame camera` or `--frame level` reads
a camera-frame cloud (flipped z up; level: then levelled, binseg.io.level_transform). --frame auto: the same points
with the missing pixels dropped and shuffled (an unorganized cloud, as a PLY export has it), read as the CLI's
--frame auto reads a cloud without extrinsics (binseg.io.camera.camera_frame_levelling; as given where it is not
recognised as a camera's own).
--turn DEG: each scan's points turned about the world z axis by DEG degrees first (a bin at another angle to the
world's axes; labels go with their points): a segmentation that depends only on the scene scores the same.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="checkpoint or .onnx (default: shipped)")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "real" / "phoxi")
    parser.add_argument("--backend", default="auto", choices=("auto", "torch", "onnx"))
    parser.add_argument("--track", action="store_true", help="one bin-tracking Segmenter for the scans, in order")
    parser.add_argument("--turn", type=float, default=0.0, metavar="DEG",
                        help="turn each scan about the world z axis by this many degrees first (see above)")
    parser.add_argument("--frame", choices=("camera", "level", "auto"), default=None,
                        help="read the scans as without extrinsics (see above)")
    from binseg.segment import add_decision_arguments, add_localize_arguments

    add_localize_arguments(parser)  # default: as the model recommends, as `binseg segment` does
    add_decision_arguments(parser)
    args = parser.parse_args()
    if not args.data.exists():
        raise SystemExit(f"real scans not found at {args.data}: pass --data DIR (a dataset or a PhoXi folder)")

    from binseg.evaluation.metrics import confusion_matrix, iou_per_class
    from binseg.io.layout import read_dataset_scans
    from binseg.segment import Segmenter

    segmenter = Segmenter.load(args.model, backend=args.backend, localize=args.localize,
                               decision_margin=args.decision_margin, track_bin=args.track,
                               refine_edges=args.refine_edges, height_prior=args.height_prior,
                               align_grid=args.align_grid)
    scans = read_dataset_scans(args.data)
    if args.turn:
        scans = [_turned(scan, args.turn) for scan in scans]
    off_level = []
    if args.frame is not None:
        scans, off_level = zip(*[_without_extrinsics(scan, args.frame) for scan in scans])
    print(f"model: {segmenter.info.get('path')} ({segmenter.backend}); data: {args.data} ({len(scans)} scans); "
          f"localize: {segmenter.localize}; decision margin: {segmenter.decision_margin:g}; height prior: "
          f"{segmenter.height_prior:g}; edge points refined: "
          f"{segmenter.refine_edges}\n")
    print("| scan | points | workpiece share | background IoU | workpiece IoU | mean IoU | ms |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    total = np.zeros((2, 2), dtype=np.int64)
    per_scan = []
    if args.track:
        segmenter.segment(scans[0].points, track=False)  # warm-up that keeps no bin: the first scan detects
    for scan in scans:
        if not args.track:
            segmenter.segment(scan.points)  # warm-up: the figure below is steady state
        start = time.perf_counter()
        result = segmenter.segment(scan.points)
        labels = result.labels
        elapsed = (time.perf_counter() - start) * 1e3
        confusion = confusion_matrix(labels.reshape(-1), scan.labels.reshape(-1))  # IGNORE (no depth) left out
        total += confusion
        background, workpiece = iou_per_class(confusion)
        per_scan.append((background + workpiece) / 2)
        share = confusion[1].sum() / confusion.sum()
        print(f"| {scan.name} | {confusion.sum():,} | {share:.1%} | {background:.2%} | {workpiece:.2%} | "
              f"{per_scan[-1]:.2%} | {elapsed:.0f} |" + (f" bin {result.localization}" if args.track else ""))
    background, workpiece = iou_per_class(total)
    print(f"| **all points** | {total.sum():,} | | {background:.2%} | {workpiece:.2%} | "
          f"**{(background + workpiece) / 2:.2%}** | |")
    print(f"\nmean over scans of the mean IoU: {np.mean(per_scan):.2%}")
    if off_level:
        print(f"the calibrated world's up, in the frames read (--frame {args.frame}): "
              + ", ".join(f"{angle:.2f}" for angle in off_level) + " degrees off their z")


def _without_extrinsics(scan, frame: str):
    """(the scan with its points as `--frame camera|level` reads them from its camera's frame, the angle in
    degrees between the calibrated world's up and the z of that frame)."""
    import dataclasses

    from binseg.io.camera import level_transform
    from binseg.io.clouds import T_UP_FROM_CAM

    cam_from_world = np.linalg.inv(np.asarray(scan.meta["camera"]["T_world_from_cam"], dtype=np.float64))
    flat = scan.points.reshape(-1, 3).astype(np.float64)
    if frame == "auto":
        return _unorganized_auto(scan, flat, cam_from_world)
    transform = T_UP_FROM_CAM @ cam_from_world
    rotation = transform[:3, :3]                       # world -> the frame read
    up = flat @ rotation.T + transform[:3, 3]
    if frame == "level":
        levelling = level_transform(up)[:3, :3]
        up, rotation = up @ levelling.T, levelling @ rotation
    world_up = rotation @ np.array([0.0, 0.0, 1.0])
    angle = float(np.degrees(np.arccos(np.clip(world_up[2], -1.0, 1.0))))
    return dataclasses.replace(scan, points=up.astype(np.float32).reshape(scan.points.shape)), angle


def _turned(scan, degrees: float):
    """The scan with its points (and its camera pose, which --frame reads) turned about the world z axis."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
    points = scan.points.reshape(-1, 3).astype(np.float64) @ turn[:3, :3].T
    meta = dict(scan.meta, camera=dict(scan.meta["camera"], T_world_from_cam=(
        turn @ np.asarray(scan.meta["camera"]["T_world_from_cam"], dtype=np.float64)).tolist()))
    return dataclasses.replace(scan, points=points.astype(np.float32).reshape(scan.points.shape), meta=meta)


def _unorganized_auto(scan, flat: np.ndarray, cam_from_world: np.ndarray):
    """_without_extrinsics for --frame auto: the scan's measured points in its camera's frame, shuffled, placed as
    --frame auto places an unorganized cloud."""
    import dataclasses

    from binseg.io.camera import camera_frame_levelling

    kept = np.flatnonzero(np.isfinite(flat).all(axis=1))
    kept = kept[np.random.default_rng(0).permutation(len(kept))]
    camera = flat[kept] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    transform = camera_frame_levelling(camera)
    if transform is None:
        transform = np.eye(4)
        print(f"{scan.name}: not recognised as a camera-frame cloud; read as z up", flush=True)
    read = camera @ transform[:3, :3].T + transform[:3, 3]
    world_up = transform[:3, :3] @ cam_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    angle = float(np.degrees(np.arccos(np.clip(world_up[2], -1.0, 1.0))))
    return dataclasses.replace(scan, points=read.astype(np.float32),
                               labels=scan.labels.reshape(-1)[kept]), angle


if __name__ == "__main__":
    main()
