"""The decision margin of a model, measured on validation scans: how much larger the workpiece logit must be
than the background's for a pixel to be called workpiece (binseg.pipeline.logits_to_frame_mask).

Why: the loss averaged over classes (the paper's) weighs every workpiece pixel as much as all background
pixels together weigh per pixel of their own, so in wide views, where workpiece is a few per cent of the
pixels, the network's even odds lie far on the workpiece side and argmax paints a halo of workpiece around
the parts. The margin that maximizes the mean IoU of the labelled points on held-out scans undoes that
shift; it is chosen on the training run's own validation scans, never on a test set.

The height prior (binseg.height_prior: its bias and its height threshold) is measured the same way, at the
chosen margin.

calibrate_margin(segmenter, sources) -> Calibration; calibrate_height_prior(segmenter, sources) ->
PriorCalibration; write_calibrated(loaded, calibration, out, prior=None) -> the checkpoint with meta
"decision_margin" (and "height_prior_*"), which Segmenter uses by default."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.evaluation.metrics import confusion_matrix, iou_per_class, mean_iou, point_truth
from binseg.height_prior import HeightPrior
from binseg.types import WORKPIECE

#: Margins tried, in logits (a margin m calls a pixel workpiece where its softmax probability > 1 / (1 + e^-m)).
MARGINS = tuple(float(m) for m in np.round(np.arange(-1.0, 4.01, 0.25), 2))
#: Height-prior biases tried by `binseg calibrate --height-priors` without values, in logits (0 = off).
PRIOR_BIASES = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 100.0)
#: ... and the prior's height thresholds: metres above the floor, and multiples of the scan's noise.
PRIOR_MIN_HEIGHTS = (0.002, 0.003, 0.005)
PRIOR_NOISE_SIGMAS = (2.0, 3.0, 4.0)


@dataclass(frozen=True)
class Calibration:
    """margin : the margin with the highest point mean IoU (the smallest of equals); table : (margin, point
    mean IoU, workpiece IoU) for every margin tried; num_scans, scan_keys : what it was measured on."""

    margin: float
    table: tuple[tuple[float, float, float], ...]
    num_scans: int
    scan_keys: tuple[str, ...]

    def to_json(self) -> dict:
        return {"margin": self.margin, "num_scans": self.num_scans, "objective": "point mean IoU",
                "table": [{"margin": m, "point_mean_iou": round(miou, 5), "workpiece_iou": round(wp, 5)}
                          for m, miou, wp in self.table]}


@dataclass(frozen=True)
class PriorCalibration:
    """prior : the height prior with the highest point mean IoU at `margin` (of equals: the smallest bias, then
    the highest thresholds); table : (HeightPrior, point mean IoU, workpiece IoU) for every candidate."""

    prior: HeightPrior
    margin: float
    table: tuple[tuple[HeightPrior, float, float], ...]
    num_scans: int

    @property
    def bias(self) -> float:
        return self.prior.bias

    def to_json(self) -> dict:
        return {**self.prior.to_meta(), "margin": self.margin, "num_scans": self.num_scans,
                "objective": "point mean IoU",
                "table": [{"bias": p.bias, "min_height": p.min_height, "noise_sigmas": p.noise_sigmas,
                           "point_mean_iou": round(miou, 5), "workpiece_iou": round(wp, 5)}
                          for p, miou, wp in self.table]}


def _difference(result, bias: float) -> np.ndarray:
    """(s, s) float32 workpiece minus background logit of a Segmentation, the height prior's bias added."""
    difference = (result.frame_logits[WORKPIECE] - result.frame_logits[1 - WORKPIECE]).astype(np.float32)
    if bias and result.frame_prior is not None:
        difference = difference + np.float32(bias) * result.frame_prior
    return difference


def point_margins(segmenter, cloud) -> tuple[np.ndarray, np.ndarray]:
    """(eligible (N,) bool, difference (N,) float32) for one cloud run through segmenter as `segment` runs it:
    difference = workpiece minus background logit of each point's pixel, eligible = points that a large
    enough difference would make workpiece (in the frame, inside the region when there is one). The labels
    at margin m are then exactly eligible & (difference > m) for a Segmenter that does not refine edge points
    (tests check this against Segmenter; labels_at_margins covers both)."""
    result = segmenter.segment(cloud, track=False)  # each scan on its own detection, as evaluate runs it
    prepared = result.prepared
    difference = _difference(result, segmenter.height_prior)
    everything = np.ones(prepared.framing.frame_shape, bool)
    eligible = result.region_labels(everything, cloud.points)[2] == WORKPIECE
    cell_difference = prepared.framing.from_frame(difference, fill_value=-np.inf).ravel()
    point_cell = prepared.depth_map.point_cell
    point_difference = np.full(len(point_cell), -np.inf, np.float32)
    projected = point_cell >= 0
    point_difference[projected] = cell_difference[point_cell[projected]]
    return eligible, point_difference


def labels_at_margins(segmenter, cloud, margins):
    """Yield the (N,) uint8 point labels `segment` gives the cloud at each margin, from one network run.
    Without edge refinement the labels at every margin come from one per-point logit difference
    (point_margins); with it (the default), each margin's pixel mask is taken back to the points as
    pipeline.segment_cloud takes it, edge points refined, so the margin is chosen for the labels users get."""
    if not segmenter.refine_edges:
        eligible, difference = point_margins(segmenter, cloud)
        for margin in margins:
            yield (eligible & (difference > margin)).astype(np.uint8)
        return
    result = segmenter.segment(cloud, track=False)  # each scan on its own detection, as evaluate runs it
    difference = _difference(result, segmenter.height_prior)
    for margin in margins:
        yield result.region_labels(difference > float(margin), cloud.points, refine_edges=True)[2]


def labels_at_priors(segmenter, cloud, priors):
    """Yield the (N,) uint8 point labels `segment` gives the cloud with each HeightPrior of `priors`, at the
    segmenter's margin and edge refinement, from one network run."""
    from binseg.pipeline import frame_height_prior

    result = segmenter.segment(cloud, track=False)
    difference = _difference(result, 0.0)
    cells, region = {}, result.grid_region
    for prior in priors:
        key = (prior.min_height, prior.noise_sigmas)
        if key not in cells:
            cells[key] = None if region is None else frame_height_prior(result.prepared, region, prior)
        frame_prior = cells[key]
        biased = difference
        if frame_prior is not None and prior.bias:
            biased = difference + np.float32(prior.bias) * frame_prior
        yield result.region_labels(biased > segmenter.decision_margin, cloud.points,
                                   refine_edges=segmenter.refine_edges)[2]


def calibrate_margin(segmenter, sources, *, margins=MARGINS, progress: bool = False) -> Calibration:
    """The margin (of `margins`) that maximizes the mean IoU of the labelled points over all `sources`
    (ScanSource list, binseg.training.dataset), pooled as benchmarks and evaluate pool them."""
    margins = sorted(set(float(m) for m in margins))
    best, table = _sweep(sources, margins, lambda cloud: labels_at_margins(segmenter, cloud, margins), progress,
                         preference=lambda margin: -margin)
    return Calibration(margin=best, table=table, num_scans=len(sources), scan_keys=tuple(s.key for s in sources))


def calibrate_height_prior(segmenter, sources, biases=PRIOR_BIASES, *, min_heights=PRIOR_MIN_HEIGHTS,
                           noise_sigmas=PRIOR_NOISE_SIGMAS, progress: bool = False) -> PriorCalibration:
    """The height prior (a bias of `biases`, logits >= 0, with a threshold of min_heights x noise_sigmas) that
    maximizes the pooled point mean IoU over `sources` at the segmenter's decision margin (calibrate that
    first, with the prior off)."""
    priors = [HeightPrior(bias=b, min_height=m, noise_sigmas=g) for m in sorted(set(min_heights))
              for g in sorted(set(noise_sigmas)) for b in sorted(set(biases))]
    best, table = _sweep(sources, priors, lambda cloud: labels_at_priors(segmenter, cloud, priors), progress,
                         preference=lambda p: (-p.bias, p.min_height, p.noise_sigmas))
    return PriorCalibration(prior=best, margin=segmenter.decision_margin, table=table, num_scans=len(sources))


def _sweep(sources, values, labels_at, progress: bool, preference):
    """(the value with the best pooled point mean IoU, of equals the one `preference` ranks highest; table of
    (value, point mean IoU, workpiece IoU)) for labels_at(cloud) yielding each value's labels in order."""
    from tqdm import tqdm

    if not sources:
        raise InputError("calibration needs at least one labelled scan, got none")
    totals = np.zeros((len(values), 2, 2), np.int64)
    for source in tqdm(sources, desc="calibrating", unit="scan", disable=not progress):
        scan = source.read()
        if scan.labels is None:
            raise InputError(f"scan {source.key} has no labels; calibration needs ground truth for every scan")
        cloud = scan.to_cloud()
        truth = point_truth(cloud)
        for k, labels in enumerate(labels_at(cloud)):
            totals[k] += confusion_matrix(labels, truth)
    table = tuple((value, mean_iou(total), float(iou_per_class(total)[WORKPIECE]))
                  for value, total in zip(values, totals))
    if not np.isfinite([row[1] for row in table]).any():
        raise InputError(f"the {len(sources)} calibration scans hold no labelled point; give labelled scans")
    best = max(table, key=lambda row: (np.nan_to_num(row[1], nan=-1.0), preference(row[0])))
    return best[0], table


def validation_sources(loaded, data: list[Path]):
    """The validation scans of the run that trained `loaded` (its meta "training": the split's seed and
    fraction, and the keys it chose), found again among `data`, the datasets the run was trained on."""
    from binseg.training.dataset import list_scan_sources, split_sources

    training = loaded.meta.get("training") or {}
    config, keys = training.get("config") or {}, training.get("val_scans")
    if not keys or "seed" not in config:
        raise InputError(f"model {loaded.path} records no validation split (it was not written by `binseg train`); "
                         "pass --all-scans to calibrate on every scan of --data (scans it was not trained on)")
    sources = list_scan_sources(data)
    if config.get("split_file"):
        wanted = set(keys)
        val = [s for s in sources if s.key in wanted]
    else:
        _, val = split_sources(sources, val_fraction=float(config.get("val_fraction", 0.1)), seed=int(config["seed"]))
    if [s.key for s in val] != list(keys):
        raise InputError(f"--data does not hold the validation scans model {loaded.path} was trained with "
                         f"({len(keys)} scans, e.g. {keys[0]}); give the same datasets, in the same order, as to "
                         "`binseg train`, or pass --all-scans with held-out scans")
    return val


def write_calibrated(loaded, calibration: Calibration, out: Path, prior: PriorCalibration | None = None) -> Path:
    """The checkpoint of `loaded` with meta "decision_margin" and the calibration record, written atomically;
    with `prior`, also meta "height_prior_*" and its record (without, the prior is off: a prior measured
    at another margin does not carry over)."""
    from binseg.network.checkpoint import save_checkpoint

    meta = {k: v for k, v in loaded.meta.items() if not k.startswith("height_prior_") and k != "prior_calibration"}
    meta = dict(meta, decision_margin=calibration.margin, calibration=calibration.to_json())
    if prior is not None:
        meta = dict(meta, **prior.prior.to_meta(), prior_calibration=prior.to_json())
    return save_checkpoint(Path(out), loaded.model, arch=loaded.arch, hyper=loaded.hyper,
                           preprocess=loaded.preprocess, meta=meta)
