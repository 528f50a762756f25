"""`train()` (extra: lightning): dataset folders -> cached frames -> Lightning Trainer -> self-describing best.pt / last.pt.
Readable top to bottom; the Trainer brings devices (CPU, CUDA, DDP via torchrun/SLURM), checkpoints,
progress bars and logs."""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import lightning as L
import numpy as np
from lightning.pytorch.utilities import rank_zero_only

from binseg._checks import InputError, NetworkMemoryError
from binseg.config import PreprocessConfig
from binseg.io.atomic import DISK_FULL_ERRNOS, DiskFullError
from binseg.training.options import TrainConfig, make_train_config, recipe_preprocess

log = logging.getLogger(__name__)


def train(*, data: list[Path], out: Path, preprocess: PreprocessConfig | None = None, **options) -> Path | None:
    """Train a network on one or more labelled datasets and return the path of the best checkpoint (None on
    the ranks other than 0 of a distributed run, which return once rank 0 has written it).

    data : dataset folders (binseg layout or a PhoXi example folder), mixed into one training set.
    out : run folder: best.pt, last.pt (self-describing, see binseg.network.checkpoint), checkpoints/
        (Lightning .ckpt, for --resume), logs/ (CSV, TensorBoard when installed), curves.png, train.json.
    preprocess : the core preprocessing; stored in the checkpoint so inference sees the same frames. None:
        the recipe's (binseg.training.options.recipe_preprocess).
    options : TrainConfig fields (binseg.training.options); those not given come from options' recipe
        ("realtime" by default, or "paper").
    """
    config = make_train_config(**options)
    if preprocess is None:
        preprocess = recipe_preprocess(config.recipe)
    if config.crop_size is not None and config.crop_size > preprocess.frame_size:
        raise InputError(f"crop size {config.crop_size} must not exceed the frame size {preprocess.frame_size}")
    import torch

    from binseg.network.build import resolve_hyper, state_shapes

    state_shapes(config.arch, in_channels=len(preprocess.input_channels), **config.hyper)  # pcnn: height only
    from binseg.training import dataset as frames
    from binseg.training.module import SegmentationModule

    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    out = Path(out)
    started = time.time()
    sources = frames.list_scan_sources([Path(d) for d in data])
    train_sources, val_sources = frames.split_sources(sources, val_fraction=config.val_fraction, seed=config.seed,
                                                      split_file=config.split_file)
    if rank_zero_only.rank == 0:  # the other ranks start when rank 0 may already be writing into out
        _check_run_folder(out, resume=config.resume)
    # Training frames keep the trained frame size (frames of one size batch together; the loss sees crops of
    # them anyway): frame growth is an inference setting that the checkpoint carries on.
    frame_preprocess = replace(preprocess, max_pixel_size=None, max_frame_size=None)
    if config.cell is not None:
        # The cell fixes what is shown (its roi) and what is background (all outside its interior).
        train_sources, val_sources, frame_preprocess = _restrict_to_cell(train_sources, val_sources, frame_preprocess,
                                                                         config.cell)
    elif config.context and config.view == "whole":
        train_sources = frames.vary_context(train_sources, seed=config.seed)
    view = "whole" if config.cell is not None else config.view  # a cell fixes the frame and the interior itself
    prior = _training_prior(config, view)
    train_paths = frames.prepare_frames(train_sources, frame_preprocess, config.cache_dir, progress=config.progress,
                                        description="training scans", view=view, prior=prior)
    val_paths = frames.prepare_frames(val_sources, frame_preprocess, config.cache_dir, progress=config.progress,
                                      description="validation scans", view=view, prior=prior)
    padding_label = padding_label_of(config)
    channels = preprocess.input_channels
    train_set = frames.FrameDataset(train_paths, augmentation=augmentation_of(config), crop_size=config.crop_size,
                                    seed=config.seed, padding_label=padding_label, input_channels=channels,
                                    with_prior=prior is not None)
    val_set = frames.FrameDataset(val_paths, padding_label=padding_label, input_channels=channels,
                                  with_prior=prior is not None)
    # Workers are re-forked each epoch (not persistent) so they see the dataset's new epoch: fresh augmentation.
    loader_options = dict(num_workers=config.num_workers, persistent_workers=False)
    train_loader = torch.utils.data.DataLoader(train_set, batch_size=config.batch_size, shuffle=True,
                                               drop_last=len(train_set) > config.batch_size, **loader_options)
    val_loader = torch.utils.data.DataLoader(val_set, batch_size=config.batch_size, **loader_options)

    L.seed_everything(config.seed, verbose=False)
    hyper = resolve_hyper(config.arch, **config.hyper)
    module = SegmentationModule(arch=config.arch, hyper=hyper, learning_rate=config.learning_rate,
                                loss=config.loss, patch_pixels=config.patch_pixels, scheduler=config.scheduler,
                                in_channels=len(channels), prior_bias=0.0 if prior is None else prior.bias)
    if config.recipe == "paper" and config.arch == "fcn8s" and config.pretrained_backbone is None \
            and config.init_from is None:
        log.warning("recipe paper without --pretrained-backbone: the VGG16 encoder starts from random weights, "
                    "where the paper starts from ImageNet's (pass torchvision's vgg16 .pth file)")
    if config.pretrained_backbone is not None:
        from binseg.network.fcn8s import load_vgg16_backbone

        load_vgg16_backbone(module.model, config.pretrained_backbone)
    # A model trained on the located bin's frames is to be used so: segment then frames each scan on its bin too.
    inherited_meta = {"localize": True} if view == "bin" else {}
    if config.init_from is not None:
        from binseg.network.checkpoint import load_checkpoint

        start = load_checkpoint(Path(config.init_from), arch=config.arch)
        module.model.load_state_dict(_start_state(start, channels, config.init_from, hyper, config.seed))
        # A model fine-tuned from one that recommends localizing the bin (the shipped model) recommends it too.
        if start.meta.get("localize"):
            inherited_meta["localize"] = True

    checkpoints = out / "checkpoints"
    last_ckpt = checkpoints / "last.ckpt"
    resume_from = last_ckpt if config.resume and last_ckpt.is_file() else None
    if resume_from is not None:
        # Refused here with a clear message when it is not plain data; Lightning then reads it weights-only too.
        _read_lightning_checkpoint(resume_from)
    saver = L.pytorch.callbacks.ModelCheckpoint(dirpath=checkpoints, filename="best", monitor="val_loss",
                                                mode="min", save_top_k=1)
    # last.ckpt of every epoch, which --resume continues from: Lightning's save_last writes it only when the
    # monitored checkpoint is saved too, so it stayed at the best epoch (and a resumed run lost every epoch
    # after it).
    latest = L.pytorch.callbacks.ModelCheckpoint(dirpath=checkpoints, filename="last", monitor=None, save_top_k=1,
                                                 every_n_epochs=1, enable_version_counter=False)
    trainer = L.Trainer(
        max_epochs=config.epochs, max_time={"minutes": config.max_minutes} if config.max_minutes else None,
        accelerator=config.accelerator, devices=config.devices, num_nodes=config.num_nodes,
        strategy=config.strategy, logger=_loggers(out), enable_progress_bar=config.progress,
        callbacks=[saver, latest, _EpochCallback(train_set, out / "curves.png")],
        log_every_n_steps=max(1, min(50, len(train_loader))), num_sanity_val_steps=0,
        enable_model_summary=False)
    try:
        trainer.fit(module, train_loader, val_loader, ckpt_path=resume_from, weights_only=True)
    except (torch.OutOfMemoryError, MemoryError, NetworkMemoryError):
        raise InputError(f"training ran out of memory on {preprocess.frame_size}-pixel frames with batch size "
                         f"{config.batch_size}; lower --batch-size, --crop-size or --frame-size") from None
    except OSError as error:  # Lightning's own writes (logs, .ckpt) on a full disk
        if error.errno not in DISK_FULL_ERRNOS:
            raise
        raise DiskFullError(f"no space left on the disk of {out} while training wrote its logs or checkpoints; "
                            "free some space or choose another --out, then run again with --resume") from None
    # Rank 0 alone exports and reports; the other ranks wait at a barrier until its files are written, so
    # every process of a DDP job ends after the run is complete (and none reads a best.pt not there yet).
    if not trainer.is_global_zero:
        trainer.strategy.barrier("binseg-export")
        return None
    try:
        return _export_run(trainer, saver, latest, out, module, config, hyper, preprocess, train_sources,
                           val_sources, started, inherited_meta)
    finally:
        trainer.strategy.barrier("binseg-export")


def _training_prior(config: TrainConfig, view: str):
    """The --init-from model's height prior (binseg.height_prior.HeightPrior) for --prior-in-loss, else None."""
    if not config.prior_in_loss:
        return None
    from binseg.height_prior import HeightPrior
    from binseg.network.checkpoint import load_checkpoint

    if view != "bin" or config.init_from is None:
        raise InputError("--prior-in-loss needs --view bin (no --cell) and an --init-from model calibrated with a "
                         "height prior (`binseg calibrate --height-priors`)")
    prior = HeightPrior.from_meta(load_checkpoint(Path(config.init_from)).meta)
    if not prior.bias:
        raise InputError(f"--prior-in-loss: --init-from {config.init_from} has no height prior; calibrate it with "
                         "`binseg calibrate --height-priors` first")
    return prior


def _start_state(start, channels: tuple[str, ...], init_from: Path, hyper: dict, seed: int) -> dict:
    """The --init-from model's weights for this run's input channels and width: the same; or a height-only
    model's first convolution widened by zero weights for the slope; or a U-Net grown to more base channels
    (binseg.network.widen). Either way the run's network starts with the old model's logits."""
    from binseg.network.build import widen_input

    state = start.model.state_dict()
    if start.hyper != hyper:
        state = _wider_state(start, state, init_from, hyper, seed)
    own = start.preprocess.input_channels
    if own == channels:
        return state
    if channels[:len(own)] != own:
        raise InputError(f"--init-from {init_from} takes input channels {','.join(own)}, this run "
                         f"{','.join(channels)}; pass --input-channels {','.join(own)}, or start from a model "
                         "with fewer channels")
    return widen_input(state, arch=start.arch, in_channels=len(channels))


def _wider_state(start, state: dict, init_from: Path, hyper: dict, seed: int) -> dict:
    """The U-Net of --init-from grown to this run's base channels; any other change of hyperparameters is
    refused."""
    from binseg.network.widen import widen_unet

    others = {key: value for key, value in hyper.items() if key != "base_channels"}
    own_others = {key: value for key, value in start.hyper.items() if key != "base_channels"}
    if start.arch != "unet" or others != own_others or hyper["base_channels"] < start.hyper["base_channels"]:
        raise InputError(f"--init-from {init_from} has hyperparameters {start.hyper}, this run {hyper}; pass the "
                         "same --hyper, or only more --base-channels for a U-Net (it is widened)")
    log.info("widening --init-from %s from %d to %d base channels", init_from, start.hyper["base_channels"],
             hyper["base_channels"])
    return widen_unet(state, old_hyper=start.hyper, base_channels=hyper["base_channels"], seed=seed)


def _restrict_to_cell(train_sources, val_sources, preprocess: PreprocessConfig, cell_path: Path):
    """(train, val, frame preprocessing) for training on a cell: the frames cover the cell's roi (unless
    the preprocessing has its own) and every measured point outside the cell's interior is background."""
    import hashlib

    from binseg.localization.cell import read_cell
    from binseg.training.dataset import ScanSource
    from binseg.types import BACKGROUND

    cell = read_cell(cell_path)
    digest = hashlib.sha256(json.dumps(cell.to_json(), sort_keys=True).encode()).hexdigest()[:16]

    def restricted(source):
        def read(source=source):
            scan = source.read()
            if scan.labels is None:
                return scan
            outside = ~cell.interior_mask(scan.points) & np.isfinite(scan.points).all(axis=-1)
            return replace(scan, labels=np.where(outside, BACKGROUND, scan.labels).astype(scan.labels.dtype))
        return ScanSource(source.key, f"{source.identity}:cell={digest}", read, source.folder)

    frame_preprocess = preprocess if preprocess.roi is not None else replace(preprocess, roi=tuple(cell.roi))
    return [restricted(s) for s in train_sources], [restricted(s) for s in val_sources], frame_preprocess


def augmentation_of(config: TrainConfig):
    """The per-sample augmentation a TrainConfig asks for (binseg.training.dataset.Augmentation)."""
    from binseg.training import dataset as frames

    if not config.augment:
        return frames.NO_AUGMENTATION
    return frames.Augmentation(scale=config.scale, noise_std=config.noise_std, dropout=config.dropout,
                               gain=config.gain, tilt=config.tilt)


def padding_label_of(config: TrainConfig) -> int:
    """The label value the frame padding gets in the loss: IGNORE, or BACKGROUND (the paper)."""
    from binseg.types import BACKGROUND, IGNORE

    return BACKGROUND if config.padding_label == "background" else IGNORE


def _export_run(trainer, saver, latest, out: Path, module, config: TrainConfig, hyper: dict,
                preprocess: PreprocessConfig, train_sources, val_sources, started: float, inherited_meta: dict) -> Path:
    """best.pt, last.pt and train.json from the checkpoints this run's ModelCheckpoint wrote; inherited_meta
    (what the --init-from model recommends) joins their meta."""
    from binseg.training import dataset as frames

    meta = {"training": {"train": frames.summarize_sources(train_sources),
                         "val": frames.summarize_sources(val_sources),
                         "val_scans": [s.key for s in val_sources],
                         "config": config.to_json(), "epochs_run": trainer.current_epoch,
                         "wall_minutes": round((time.time() - started) / 60, 2)}}
    meta.update(inherited_meta)
    if not saver.best_model_path:
        raise InputError(f"training stopped before its first epoch ended, so there is no model to write; raise "
                         f"--max-minutes (got {config.max_minutes})")
    best = _export_lightning_checkpoint(Path(saver.best_model_path), out / "best.pt", module, hyper, preprocess,
                                        meta)
    _export_lightning_checkpoint(Path(latest.best_model_path), out / "last.pt", module, hyper, preprocess, meta)
    margin = _calibrate_best(best, val_sources, config) if config.calibrate else None
    from binseg.io.atomic import atomic_write_json

    atomic_write_json(out / "train.json", {"preprocess": preprocess.to_json(), "arch": config.arch,
                                           "hyper": hyper, **meta["training"], "best": str(best),
                                           "decision_margin": margin})
    return best


def _calibrate_best(best: Path, val_sources, config: TrainConfig) -> float:
    """best.pt with the decision margin `binseg calibrate` measures on this run's validation scans (each segmented
    as `segment` would, with the run's --cell), so that a model fresh from `train` is ready to ship; and, where
    the model has a bin to work in (a --cell, or it localizes the bin), the height prior's bias at that margin,
    as `binseg calibrate --height-priors` measures it."""
    from binseg.evaluation.calibrate import calibrate_height_prior, calibrate_margin, write_calibrated
    from binseg.network.checkpoint import load_checkpoint
    from binseg.segment import Segmenter

    loaded = load_checkpoint(best)
    segmenter = Segmenter.from_loaded(loaded, num_threads=config.num_threads, cell=config.cell,
                                      decision_margin=0.0, track_bin=False, height_prior=0.0)
    calibration = calibrate_margin(segmenter, val_sources, progress=config.progress)
    prior = None
    if segmenter.cell is not None or segmenter.localize:
        segmenter.decision_margin = calibration.margin
        prior = calibrate_height_prior(segmenter, val_sources, progress=config.progress)
    write_calibrated(loaded, calibration, best, prior)
    log.info("best.pt calibrated on %d validation scans: decision margin %g, height prior %s", calibration.num_scans,
             calibration.margin, "off" if prior is None else f"{prior.bias:g}")
    return calibration.margin


def _export_lightning_checkpoint(ckpt: Path, target: Path, module, hyper: dict, preprocess: PreprocessConfig,
                                 meta: dict) -> Path:
    """Lightning .ckpt -> binseg checkpoint (weights + everything needed to use them)."""
    from binseg.network.build import create_model
    from binseg.network.checkpoint import save_checkpoint

    arch = module.hparams["arch"]
    model = create_model(arch, in_channels=len(preprocess.input_channels), **hyper)
    record = _read_lightning_checkpoint(ckpt)
    state = {k[len("model."):]: v for k, v in record["state_dict"].items() if k.startswith("model.")}
    try:
        model.load_state_dict(state)
    except RuntimeError:
        raise InputError(f"Lightning checkpoint {ckpt} holds weights of another network than this run's "
                         f"{arch} {hyper}; train into a new --out folder") from None
    callback = next((v for k, v in record.get("callbacks", {}).items() if "ModelCheckpoint" in k), {})
    score = callback.get("best_model_score")
    meta = {**meta, "epoch": record.get("epoch"), "global_step": record.get("global_step"),
            "best_val_loss": None if score is None else float(score)}
    return save_checkpoint(target, model, arch=arch, hyper=hyper, preprocess=preprocess, meta=meta)


def _check_run_folder(out: Path, *, resume: bool) -> None:
    """A new run needs an empty or new folder: Lightning would write best-v1.ckpt beside an old best.ckpt, and
    best.pt, curves and logs of two runs would mix. A resumed run needs the folder's last.ckpt."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} must be a folder, got a file; pass a new --out folder")
    used = out.is_dir() and any(out.iterdir())
    if used and not resume:
        raise InputError(f"--out {out} already holds files (an earlier run?); pass --resume to continue that run "
                         "from its checkpoints/last.ckpt, or a new --out folder")
    if used and resume and not (out / "checkpoints" / "last.ckpt").is_file():
        raise InputError(f"--resume needs {out / 'checkpoints' / 'last.ckpt'}, which does not exist; pass the "
                         "--out folder of the run to continue, or drop --resume and pass a new --out folder")


def _read_lightning_checkpoint(ckpt: Path) -> dict:
    """A Lightning .ckpt as plain data (weights-only: a planted pickle is refused, never run)."""
    from binseg.network.torchfile import load_plain_torch_file

    record = load_plain_torch_file(ckpt, what="Lightning checkpoint",
                                   hint="delete it, or train into a new --out folder")
    if not isinstance(record, dict) or not isinstance(record.get("state_dict"), dict):
        raise InputError(f"Lightning checkpoint {ckpt} must hold a state_dict, got a foreign torch file; delete "
                         "it, or train into a new --out folder")
    return record


def _loggers(out: Path) -> list:
    from lightning.pytorch.loggers import CSVLogger

    loggers = [CSVLogger(out, name="logs")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        import tensorboard  # noqa: F401  (optional; the CSV log is always there)

        loggers.append(TensorBoardLogger(out, name="tensorboard"))
    except ImportError:
        pass
    return loggers


class _EpochCallback(L.pytorch.callbacks.Callback):
    """Sets the dataset's epoch (fresh augmentation each epoch) and redraws curves.png after validation."""

    def __init__(self, dataset, picture: Path):
        self.dataset, self.picture, self.history = dataset, picture, []

    def on_train_epoch_start(self, trainer, module):
        self.dataset.epoch = trainer.current_epoch

    def on_train_epoch_end(self, trainer, module):
        # Lightning validates inside the training epoch, so both losses of this epoch are known here.
        if not trainer.is_global_zero:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
        self.history.append({"epoch": trainer.current_epoch, **metrics})
        write_curves(self.picture, self.history)


def write_curves(path: Path, history: list[dict]) -> None:
    """PNG of train/val loss and val mean IoU per epoch (atomic)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from binseg.io.atomic import atomic_write_bytes

    epochs = [h["epoch"] for h in history]
    figure, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5))
    for key, label in (("train_loss_epoch", "train loss"), ("val_loss", "val loss")):
        values = [h.get(key) for h in history]
        if any(v is not None for v in values):
            left.plot(epochs, [float("nan") if v is None else v for v in values], label=label)
    left.set_xlabel("epoch"), left.set_ylabel("cross-entropy"), left.legend(), left.set_yscale("log")
    right.plot(epochs, [h.get("val_mean_iou", float("nan")) for h in history], color="tab:green")
    right.set_xlabel("epoch"), right.set_ylabel("val mean IoU")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def read_train_summary(out: Path) -> dict:
    path = Path(out) / "train.json"
    return json.loads(path.read_text()) if path.is_file() else {}
