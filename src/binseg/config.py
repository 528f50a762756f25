"""Frozen dataclasses, one per stage: the single home of every default. Only pipeline.py, training/ and
cli.py read them; library functions take keyword arguments."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from binseg._checks import InputError, check_frame_size, check_kernel
from binseg.projection.grid import PIXEL_SIZE_RULES
from binseg.types import DEFAULT_FRAME_SIZE, DEFAULT_PIXEL_SIZE


#: What standardization takes its mean and standard deviation over (PreprocessConfig.standardize_over).
STANDARDIZE_OVER = ("grid", "frame")


@dataclass(frozen=True)
class PreprocessConfig:
    """Everything that turns a cloud into the network input; saved in every checkpoint so that training
    and inference can never drift apart.

    pixel_size : the paper's resolution factor r, metres per pixel.
    pixel_size_rule : "paper" (r, or 2r when both sides exceed the frame), "auto" (smallest listed r that
        fits the frame), "fixed" (r; crop what exceeds).
    frame_size : network input side s_r, pixels, a multiple of 32.
    fill_kernel : k of blur-k hole filling (odd).
    roi : optional (x_min, x_max, y_min, y_max) in metres to project instead of the cloud's bounding box.
    spike_height : a cell this many metres above (or below) all its valid neighbours is a stray point's and
        becomes a hole before filling (filling.remove_spikes); None keeps every cell.
    height_input : how heights become the network input, one of framing.HEIGHT_INPUTS ("standardized": the
        paper's; "relative", "support" and "floor": metric heights, see binseg.framing.encode_heights).
    standardize_over : "grid" (the statistics of the grid pixels; padding set to 0) or "frame" (the paper:
        the whole zero-padded frame, padding included as height 0; `binseg train --recipe paper`).
    input_channels : the network's input channels, one of framing.INPUT_CHANNELS: ("height",) (the encoded
        heights) or ("height", "slope") (and their local slope, framing.slope_channel); the model takes
        len(input_channels) channels. A record without it (every model before issue 10) is ("height",).
    max_pixel_size, max_frame_size : frame growth, for a roi only (the located bin, a cell, --roi; both None:
        the frame is always frame_size). A map larger than frame_size gets the smallest frame of multiples of 32
        that holds it, each side at most max_frame_size. Under rule "auto", a map that fits frame_size only at a
        pixel coarser than max_pixel_size is projected at the coarsest listed size within it instead (beyond
        max_frame_size: the rule's pixel at max_frame_size). A fully convolutional network runs on any frame,
        while a part seen at coarse pixels is lost (docs/MODEL.md, "Frame growth"). Absent from older records.
    """

    pixel_size: float = DEFAULT_PIXEL_SIZE
    pixel_size_rule: str = "paper"
    frame_size: int = DEFAULT_FRAME_SIZE
    fill_kernel: int = 5
    roi: tuple[float, float, float, float] | None = None
    height_input: str = "standardized"
    spike_height: float | None = 0.05
    standardize_over: str = "grid"
    input_channels: tuple[str, ...] = ("height",)
    max_pixel_size: float | None = None
    max_frame_size: int | None = None

    def __post_init__(self) -> None:
        from binseg.framing import HEIGHT_INPUTS, check_input_channels

        if self.height_input not in HEIGHT_INPUTS:
            raise InputError(f"height input must be one of {', '.join(HEIGHT_INPUTS)}, got {self.height_input!r}")
        if self.pixel_size_rule not in PIXEL_SIZE_RULES:
            raise InputError(f"pixel size rule must be one of {', '.join(PIXEL_SIZE_RULES)}, got {self.pixel_size_rule!r}")
        if not self.pixel_size > 0:
            raise InputError(f"pixel size must be a positive number of metres, got {self.pixel_size}")
        check_frame_size(self.frame_size)
        check_kernel(self.fill_kernel)
        if self.spike_height is not None and not self.spike_height > 0:
            raise InputError(f"spike height must be a positive number of metres or None, got {self.spike_height}")
        if self.standardize_over not in STANDARDIZE_OVER:
            raise InputError(f"standardize_over must be one of {', '.join(STANDARDIZE_OVER)}, got "
                             f"{self.standardize_over!r}")
        if self.roi is not None:
            object.__setattr__(self, "roi", tuple(float(v) for v in self.roi))
        object.__setattr__(self, "input_channels", check_input_channels(self.input_channels))
        if (self.max_pixel_size is None) != (self.max_frame_size is None):
            raise InputError("frame growth needs both max_pixel_size and max_frame_size (or neither), got "
                             f"{self.max_pixel_size} and {self.max_frame_size}")
        if self.max_frame_size is not None:
            if isinstance(self.max_pixel_size, bool) or not (isinstance(self.max_pixel_size, (int, float))
                                                             and self.max_pixel_size > 0):
                raise InputError(f"max pixel size must be a positive number of metres, got {self.max_pixel_size!r}")
            if check_frame_size(self.max_frame_size) < self.frame_size:
                raise InputError(f"max frame size must be at least the frame size {self.frame_size}, got "
                                 f"{self.max_frame_size}")
            object.__setattr__(self, "max_pixel_size", float(self.max_pixel_size))

    def to_json(self) -> dict:
        record = asdict(self)
        # The default is left out, so that every record written before the field existed (checkpoints, frame
        # cache keys, experiment plans) reads the same; from_json restores it.
        if record["input_channels"] == ("height",):
            del record["input_channels"]
        else:
            record["input_channels"] = list(record["input_channels"])
        for name in ("max_pixel_size", "max_frame_size"):
            if record[name] is None:
                del record[name]
        return record

    @classmethod
    def from_json(cls, record: dict) -> "PreprocessConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(record) - known
        if unknown:
            raise InputError(f"unknown preprocessing keys {sorted(unknown)}; expected {sorted(known)}")
        return cls(**record)


#: What `binseg train` uses unless told otherwise, and the shipped model's setting: the real-time CPU
#: network's 256-pixel frames, with the smallest listed pixel size from 2 mm that fits the bin
#: (docs/NETWORKS.md, docs/MODEL.md). The paper's setting is PreprocessConfig() itself: 800 pixels, 1 mm.
REALTIME_PREPROCESS = PreprocessConfig(frame_size=256, pixel_size=0.002, pixel_size_rule="auto")


#: A scan whose whole view does not fit the model's frame (a wide sensor far away) is seen as the bin and this
#: much around it, metres: in training (the simulated bin's footprint) and at inference (the located bin).
WIDE_VIEW_MARGIN = 0.3
