"""An exponential moving average of the weights (``optim.ema``): the model a run hands on.

A run's weights wander from one validation to the next: on the quickstart's data, 7 minutes of OPA
went from 0.0068 to 0.0092 validation MSE between epochs (copy-last 0.0095), and the test score of
the weights the budget happened to end on ranged 0.83-0.99 x copy-last over two seeds. The average
of the recent weights (Polyak averaging, as ``torch.optim.swa_utils``' EMA) is the usual cure:
validation, ``best.ckpt`` and ``last.ckpt`` all judge and hold the average, while the optimiser goes
on from the current weights (kept in the checkpoint as ``current_model_state``, so a resumed run
goes on exactly). Buffers (BatchNorm's statistics, the fitted motion scales and do-no-harm steps set
at validation) are the current model's, not averaged.

Only the weights that train are averaged: a frozen segmenter is 18 of OPA's 20 M weights, and
averaging it too (``AveragedModel`` averages a module whole) cost a dynamics-stage step a third of
its time. Lightning's own ``WeightAveraging`` copies the whole LightningModule, data loaders and
their memory-mapped caches included.
"""
from __future__ import annotations

from typing import Any

import lightning as L
import torch

PREFIX = "model."


def warmed_decay(decay: float, averaged: int) -> float:
    """The decay of the update after ``averaged`` earlier ones: min(decay, (1 + n) / (10 + n)) (TensorFlow's
    ExponentialMovingAverage with num_updates), so that a short run's average does not hold on to its first,
    untrained weights (at 0.98 from the start, 140 steps would still weigh the first 50 by a quarter)."""
    return min(decay, (1.0 + averaged) / (10.0 + averaged))


class WeightEMA(L.Callback):
    """After every optimiser step, average <- d * average + (1 - d) * current with d = :func:`warmed_decay`,
    over the model's parameters that require gradients (the first step copies them)."""

    def __init__(self, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"optim.ema must be in (0, 1) (or 0: off), got {decay}")
        self.decay = decay
        self.names: list[str] = []
        self.params: list[torch.Tensor] = []  # the model's own, in the order of ``names``
        self.average: list[torch.Tensor] = []
        self.averaged = 0  # updates so far
        self._swapped = False

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage == "fit" and not self.names:
            self.names = [n for n, p in pl_module.model.named_parameters() if p.requires_grad]

    def _bind(self, pl_module: L.LightningModule) -> None:
        """The parameters as they are once the model is on its device (the average lives beside them)."""
        named = dict(pl_module.model.named_parameters())
        self.params = [named[n] for n in self.names]

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._bind(pl_module)
        if not self.average:  # a fresh run; a resumed one has its average from the checkpoint
            self.average = [p.detach().clone() for p in self.params]

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        current = [p.detach() for p in self.params]
        with torch.no_grad():
            if self.averaged == 0:
                torch._foreach_copy_(self.average, current)
            else:
                torch._foreach_lerp_(self.average, current, 1.0 - warmed_decay(self.decay, self.averaged))
        self.averaged += 1

    def _swap(self, pl_module: L.LightningModule) -> None:
        with torch.no_grad():
            for avg, cur in zip(self.average, self.params):
                tmp = avg.clone()
                avg.copy_(cur)
                cur.copy_(tmp)
        self._swapped = not self._swapped

    def on_validation_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.averaged and trainer.state.fn == "fit":
            self._swap(pl_module)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._swapped:
            self._swap(pl_module)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        if not self.averaged:
            return
        current = checkpoint["state_dict"]
        average = {PREFIX + n: a.detach().clone() for n, a in zip(self.names, self.average)}
        checkpoint["current_model_state"] = current
        checkpoint["state_dict"] = {k: average.get(k, v) for k, v in current.items()}
        checkpoint["ema"] = {"decay": self.decay, "averaged": self.averaged}

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        # Lightning has loaded "state_dict" (the average) into the module by now: the average takes it, and the
        # module goes back to the weights the optimiser had.
        if "current_model_state" not in checkpoint or not self.names:
            return  # a checkpoint written without averaging: the average starts from its weights
        saved = checkpoint["state_dict"]
        self._bind(pl_module)
        self.average = [saved[PREFIX + n].to(p.device, p.dtype).clone() if PREFIX + n in saved else p.detach().clone()
                        for n, p in zip(self.names, self.params)]
        self.averaged = int(checkpoint.get("ema", {}).get("averaged", 1))
        pl_module.load_state_dict(checkpoint["current_model_state"])

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # The model a finished run leaves in memory is the one its checkpoints hold.
        if self.averaged:
            with torch.no_grad():
                torch._foreach_copy_(self.params, self.average)
