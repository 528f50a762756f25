"""The one LightningModule: model, loss, metrics, optimizer. Batches are ((B, C, s, s) float32 frames,
(B, s, s) int64 labels with IGNORE on padding). The patch-wise baseline trains on patches around randomly
drawn labelled pixels of the same frames."""

from __future__ import annotations

import lightning as L
import numpy as np
import torch

from binseg._checks import InputError
from binseg.evaluation.metrics import mean_iou, pixel_accuracy
from binseg.network.build import create_model
from binseg.network.pcnn import extract_patches
from binseg.training.losses import get_loss
from binseg.types import IGNORE, WORKPIECE


class SegmentationModule(L.LightningModule):
    """arch/hyper : the network (see binseg.network.build). learning_rate : Adam's step size.
    loss : a key of binseg.training.losses.LOSSES. patch_pixels : pixels drawn per batch for patch-wise models.
    scheduler : "plateau" (halve the step when the validation loss stalls) or "none" (a fixed step, the paper).
    in_channels : C, the input channels of the frames (len(PreprocessConfig.input_channels)).
    prior_bias : with batches of ((B, C, s, s) frames, labels, (B, s, s) height-prior cells), the loss sees the
        logits with this many logits added to the workpiece logit of the prior's cells, as segment decides
        (binseg.height_prior): the network is trained to complement the prior's vote, not to repeat it."""

    def __init__(self, *, arch: str, hyper: dict, learning_rate: float, loss: str = "class_mean",
                 patch_pixels: int = 1024, scheduler: str = "plateau", in_channels: int = 1, prior_bias: float = 0.0):
        super().__init__()
        self.save_hyperparameters()
        self.model = create_model(arch, in_channels=in_channels, **hyper)
        self.loss_fn = get_loss(loss)
        self.learning_rate = learning_rate
        self.patch_pixels = patch_pixels
        self.prior_bias = float(prior_bias)
        if scheduler not in ("plateau", "none"):
            raise InputError(f"scheduler must be plateau or none, got {scheduler!r}")
        self.scheduler = scheduler
        self.register_buffer("val_confusion", torch.zeros(2, 2, dtype=torch.long), persistent=False)

    def _logits_and_targets(self, frames: torch.Tensor, labels: torch.Tensor,
                            prior: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if not getattr(self.model, "is_patchwise", False):
            logits = self.model(frames)
            if prior is not None and self.prior_bias:
                vote = torch.zeros_like(logits)
                vote[:, WORKPIECE] = self.prior_bias * prior
                logits = logits + vote
            return logits, labels
        batch_index, rows, cols = torch.nonzero(labels != IGNORE, as_tuple=True)
        if len(rows) > self.patch_pixels:
            chosen = torch.randperm(len(rows), device=rows.device)[: self.patch_pixels]
            batch_index, rows, cols = batch_index[chosen], rows[chosen], cols[chosen]
        patches = extract_patches(frames, batch_index, rows, cols, self.model.patch_size)
        return self.model(patches), labels[batch_index, rows, cols]

    def training_step(self, batch, batch_index):
        logits, targets = self._logits_and_targets(*batch)
        loss = self.loss_fn(logits, targets)
        self.log("train_loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=len(batch[0]))
        return loss

    def on_validation_epoch_start(self) -> None:
        self.val_confusion.zero_()

    def validation_step(self, batch, batch_index):
        logits, targets = self._logits_and_targets(*batch)
        loss = self.loss_fn(logits, targets)
        self.log("val_loss", loss, on_epoch=True, prog_bar=True, batch_size=len(batch[0]), sync_dist=True)
        keep = targets != IGNORE
        predicted = logits.argmax(dim=1)[keep]
        self.val_confusion += torch.bincount(targets[keep] * 2 + predicted, minlength=4).reshape(2, 2)

    def on_validation_epoch_end(self) -> None:
        confusion = self.trainer.strategy.reduce(self.val_confusion.clone(), reduce_op="sum")
        confusion = confusion.cpu().numpy()
        for name, value in (("val_mean_iou", mean_iou(confusion)), ("val_pixel_accuracy", pixel_accuracy(confusion))):
            self.log(name, float(np.nan_to_num(value)), prog_bar=name == "val_mean_iou", sync_dist=False)

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.model.parameters(), lr=self.learning_rate)
        if self.scheduler == "none":
            return optimizer
        # Halve the step when validation stalls: a time-boxed CPU run has no known epoch count for a
        # cosine schedule, and a constant step leaves the noisy late epochs where the best model is picked.
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(optimizer, mode="min", factor=0.5, patience=4)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "monitor": "val_loss"}}
