"""The one Adam + cosine-schedule loop behind the lighting fit and the prior-free baseline."""

from __future__ import annotations

import threading
from typing import Callable

import torch

from ..errors import Cancelled


def total_variation(t: torch.Tensor, reduce: str = "mean") -> torch.Tensor:
    """Anisotropic L1 total variation of a [C, H, W] tensor over H and W; `reduce` "mean" or "sum"."""
    dy, dx = (t[:, 1:] - t[:, :-1]).abs(), (t[:, :, 1:] - t[:, :, :-1]).abs()
    return dy.mean() + dx.mean() if reduce == "mean" else dy.sum() + dx.sum()


def adam_fit(groups: list[dict], steps: int, loss_fn: Callable[[], tuple[torch.Tensor, float]], eta_min: float,
             cancel: threading.Event | None = None,
             on_step: Callable[[int, float], None] | None = None) -> list[float]:
    """`steps` Adam steps on the parameter groups, the learning rates annealed to `eta_min` on a cosine.

    loss_fn() -> (the loss to minimize, the number to record for this step); on_step(it, recorded) runs after
    each update. Raises Cancelled when `cancel` is set. Returns the recorded numbers.
    """
    opt = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=eta_min)
    history = []
    for it in range(steps):
        if cancel is not None and cancel.is_set():
            raise Cancelled()
        loss, value = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(value)
        if on_step is not None:
            on_step(it, value)
    return history
