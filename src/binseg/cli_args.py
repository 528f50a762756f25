"""Argparse helpers shared by the commands that read scans (project, segment, autolabel, train, ...): input
options and loading, preprocessing options, input expansion. Each command's handler lives with its stage."""

from __future__ import annotations

import argparse
import glob
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.clouds import CLOUD_SUFFIXES, FRAMES, UNITS

__all__ = ["add_input_arguments", "load_input_cloud", "add_preprocess_arguments", "preprocess_config_from_args",
           "add_roi_argument", "expand_inputs"]


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """Options every command that reads a scan shares (project, segment, ...)."""
    group = parser.add_argument_group("input")
    group.add_argument("--intrinsics", type=Path, help="pinhole intrinsics JSON (fx, fy, cx, cy) for depth images")
    group.add_argument("--extrinsics", type=Path, help="camera-to-world 4x4 transform (JSON, NPY or text), metres")
    group.add_argument("--units", choices=tuple(UNITS), default="m", help="units of the file (default m)")
    group.add_argument("--frame", choices=FRAMES, default="auto",
                       help="world: z already up; camera: camera-frame cloud looking down (distance becomes "
                            "height); level: a camera-frame cloud from a tilted sensor without extrinsics, turned "
                            "so that its table or floor is level; auto: camera for depth images without "
                            "extrinsics, level for clouds in their camera's frame (an organized one by its pixel "
                            "grid, an unorganized one by its points on the pixel rays), else world (default)")
    group.add_argument("--depth-scale", type=float, default=0.001, help="metres per count of a 16-bit depth PNG")


def load_input_cloud(path: Path, args):
    """read_cloud with the options of add_input_arguments. A cloud with no extrinsics that is in fact in its camera's
    frame (io.camera.is_camera_frame: an organized one by its pixel grid, an unorganized one by its points on the
    pixel rays) is read as --frame level under --frame auto, and gets a note on stderr either way: read as z up,
    its floor would be where the camera is."""
    from binseg.io.camera import camera_frame_levelling, is_camera_frame
    from binseg.io.clouds import read_cloud
    from binseg.types import PointCloud

    cloud = read_cloud(path, intrinsics=args.intrinsics, extrinsics=args.extrinsics, units=args.units,
                       frame=args.frame, depth_scale=args.depth_scale)
    if args.extrinsics is not None or args.intrinsics is not None or args.frame not in ("world", "auto"):
        return cloud
    as_read = cloud.points if cloud.organized_shape is None else cloud.points.reshape(*cloud.organized_shape, 3)
    evidence = "its points lie on a camera's pixel rays" if cloud.organized_shape is None else \
        "x/z and y/z follow the pixel grid"
    if args.frame == "world" and is_camera_frame(as_read):
        print(f"note: {path} looks like a camera-frame cloud ({evidence}), read here as z up as --frame world asks; "
              "give --extrinsics T_world_from_cam, or --frame level (a tilted camera)", file=sys.stderr)
    elif args.frame == "auto":  # read as given (z up): the points are still the camera's own
        transform = camera_frame_levelling(as_read)
        if transform is not None:
            print(f"note: {path} looks like a camera-frame cloud ({evidence}): read as --frame level, levelled on its "
                  "table or floor; give --extrinsics T_world_from_cam, or --frame world to read it as z up",
                  file=sys.stderr)
            points = cloud.points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
            cloud = PointCloud(points=points.astype(np.float32), organized_shape=cloud.organized_shape,
                               labels=cloud.labels)
    return cloud


def add_roi_argument(parser) -> None:
    parser.add_argument("--roi", type=float, nargs=4, metavar=("XMIN", "XMAX", "YMIN", "YMAX"), default=None,
                        help="project only this XY box (metres, after --units and --extrinsics), e.g. the bin, "
                             "instead of the robust extent of the cloud; points outside get background")


def add_preprocess_arguments(parser: argparse.ArgumentParser, defaults: dict | None = None) -> None:
    """defaults : {name: PreprocessConfig} whose values each flag's help lists, the first named "default" being
    the one that applies when the flag is left out (None: {"default": PreprocessConfig()})."""
    from binseg.config import PreprocessConfig
    from binseg.framing import HEIGHT_INPUTS, INPUT_CHANNELS

    defaults = defaults or {"default": PreprocessConfig()}

    def shown(value) -> str:
        texts = {name: value(config) for name, config in defaults.items()}
        first = next(iter(texts.values()))
        return "; ".join(f"{name} {text}" if index == 0 else f"{name}: {text}"
                         for index, (name, text) in enumerate(texts.items()) if index == 0 or text != first)

    group = parser.add_argument_group("preprocessing")
    group.add_argument("--pixel-size", default=None, metavar="MM|auto",
                       help=f"resolution factor r in millimetres ({shown(lambda c: f'{c.pixel_size * 1000:g}')}), "
                            "applied by --pixel-size-rule, or 'auto' for the rule auto")
    group.add_argument("--pixel-size-rule", choices=("paper", "auto", "fixed"), default=None,
                       help="paper: r or 2r when both sides exceed the frame; auto: smallest listed size >= r "
                            f"that fits; fixed: r, crop the rest ({shown(lambda c: c.pixel_size_rule)})")
    group.add_argument("--frame-size", type=int, default=None,
                       help=f"network frame side, multiple of 32 ({shown(lambda c: c.frame_size)})")
    group.add_argument("--fill-kernel", type=int, default=None,
                       help=f"k of blur-k hole filling ({shown(lambda c: c.fill_kernel)})")
    group.add_argument("--height-input", choices=HEIGHT_INPUTS, default=None,
                       help="network input: standardized heights (the paper), or metric heights above the median "
                            "(relative), the dominant horizontal plane (support) or the located bin floor (floor) "
                            f"({shown(lambda c: c.height_input)})")
    group.add_argument("--input-channels", choices=[",".join(option) for option in INPUT_CHANNELS], default=None,
                       metavar="height|height,slope",
                       help="network input channels: the encoded heights (height), or the heights and their local "
                            "slope in metres per metre (height,slope) "
                            f"({shown(lambda c: ','.join(c.input_channels))})")
    add_roi_argument(group)


def preprocess_config_from_args(args, base=None):
    """The PreprocessConfig of base (default PreprocessConfig()) with the options of add_preprocess_arguments."""
    from binseg.config import PreprocessConfig

    config = base or PreprocessConfig()
    changes = {}
    if args.pixel_size is not None:
        if str(args.pixel_size).lower() == "auto":
            changes["pixel_size_rule"] = "auto"
        else:
            try:
                changes["pixel_size"] = float(args.pixel_size) / 1000
            except ValueError:
                raise InputError(f"--pixel-size must be millimetres or 'auto', got {args.pixel_size!r}")
    if getattr(args, "pixel_size_rule", None) is not None:
        changes["pixel_size_rule"] = args.pixel_size_rule
    if args.frame_size is not None:
        changes["frame_size"] = args.frame_size
    if args.fill_kernel is not None:
        changes["fill_kernel"] = args.fill_kernel
    if getattr(args, "height_input", None) is not None:
        changes["height_input"] = args.height_input
    if getattr(args, "input_channels", None) is not None:
        changes["input_channels"] = tuple(args.input_channels.split(","))
    if args.roi is not None:
        changes["roi"] = tuple(args.roi)
    return replace(config, **changes) if changes else config


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files, folders (their cloud files, sorted) and globs -> a list of files; each must exist."""
    files: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES and p.is_file())
            if not found:
                raise InputError(f"input folder {path} holds no point-cloud file ({', '.join(CLOUD_SUFFIXES)})")
            files += found
        elif any(char in item for char in "*?["):
            matches = sorted(Path(p) for p in glob.glob(item))
            if not matches:
                raise InputError(f"input pattern {item!r} matches no file; check the folder and the pattern")
            files += matches
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f"input cloud not found: {path}")
    return files
