"""Fitting helpers shared by the torch models: optimiser settings, the training loop, seeding."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass
class FitConfig:
    """Optimisation settings shared by the torch models.

    Attributes:
        epochs: maximum epochs.
        batch_size: rows per step.
        lr: Adam learning rate.
        weight_decay: L2 penalty (AdamW style).
        patience: epochs without validation improvement before stopping.
        max_train_rows: subsample the training rows per epoch to at most this many (speed).
    """

    epochs: int = 40
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-5
    patience: int = 6
    max_train_rows: int = 0


def fit_network(net: nn.Module, loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                train: tuple[torch.Tensor, ...], val: tuple[torch.Tensor, ...] | None,
                cfg: FitConfig, seed: int, label: str = "training",
                progress: bool = True) -> dict:
    """Minibatch Adam with early stopping on the validation loss; restores the best weights.

    Args:
        net: the network (trained in place).
        loss_fn: ``loss_fn(net, batch_tensors) -> scalar``; batches are row slices of ``train``.
        train: tensors sharing their first dimension.
        val: validation tensors (same layout) or ``None`` (then the training loss decides).
        cfg: optimisation settings.
        seed: seeds the initial shuffle order (the caller seeds the weights).
        label: progress-bar label.
        progress: show a rich progress bar on stderr.

    Returns:
        ``{"epochs": n, "best_epoch": i, "train_loss": [...], "val_loss": [...]}``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    n = train[0].shape[0]
    best, best_state, best_epoch, stale = float("inf"), None, -1, 0
    hist = {"train_loss": [], "val_loss": []}
    prog = _progress(progress)
    task = prog.add_task(label, total=cfg.epochs) if prog else None
    try:
        for epoch in range(cfg.epochs):
            net.train()
            perm = torch.randperm(n, generator=gen)
            if cfg.max_train_rows and n > cfg.max_train_rows:
                perm = perm[:cfg.max_train_rows]
            total, count = 0.0, 0
            for i in range(0, perm.shape[0], cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = loss_fn(net, tuple(t[idx] for t in train))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * idx.shape[0]
                count += idx.shape[0]
            sched.step()
            hist["train_loss"].append(total / max(count, 1))
            net.eval()
            with torch.no_grad():
                score = (_batched_loss(net, loss_fn, val, 8192) if val is not None
                         else hist["train_loss"][-1])
            hist["val_loss"].append(score)
            if score < best - 1e-6:
                best, best_epoch, stale = score, epoch, 0
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            else:
                stale += 1
            if prog:
                prog.update(task, advance=1, description=f"{label} val {score:.4f}")
            if stale >= cfg.patience:
                break
    finally:
        if prog:
            prog.stop()
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    hist.update(epochs=len(hist["train_loss"]), best_epoch=best_epoch)
    return hist


def fine_tune_network(net: nn.Module, loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                      train: tuple[torch.Tensor, ...], val: tuple[torch.Tensor, ...],
                      cfg: FitConfig, seed: int, strengths: Sequence[float]) -> dict:
    """Fine-tune ``net`` with an L2 pull toward its current weights; the pull chosen on ``val``.

    For each strength λ the network restarts from its current (base) weights θ₀ and minimises
    ``loss + λ · Σ (θ − θ₀)²`` with early stopping on the validation loss (without the
    penalty); the candidate with the lowest validation loss is kept, and the base weights
    themselves are a candidate (λ = ∞), so fine-tuning never ends worse on ``val`` than the base.

    Args:
        net: the network (modified in place to the chosen candidate).
        loss_fn: ``loss_fn(net, batch) -> scalar`` as in `fit_network`.
        train, val: tensors sharing their first dimension (``val`` is required).
        cfg: optimisation settings of every candidate.
        seed: seeds each candidate's shuffle order (the same for every λ).
        strengths: the λ candidates (> 0).

    Returns:
        ``{"strength": λ or None (base kept), "val_loss_base", "val_loss",
        "candidates": {str(λ): val loss}, "epochs": {str(λ): epochs}}``.
    """
    anchor = [p.detach().clone() for p in net.parameters()]
    base_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    net.eval()
    with torch.no_grad():
        base_val = _batched_loss(net, loss_fn, val, 8192)
    best_val, best_strength, best_state = base_val, None, base_state
    candidates, epochs = {}, {}
    for strength in strengths:
        net.load_state_dict(base_state)

        def anchored(n: nn.Module, batch: tuple, lam: float = float(strength)) -> torch.Tensor:
            loss = loss_fn(n, batch)
            if n.training:  # the validation loss is the task's alone
                loss = loss + lam * sum(((p - a) ** 2).sum()
                                        for p, a in zip(n.parameters(), anchor, strict=True))
            return loss

        hist = fit_network(net, anchored, train, val, cfg, seed, progress=False)
        score = min(hist["val_loss"]) if hist["val_loss"] else float("inf")
        candidates[f"{strength:g}"] = score
        epochs[f"{strength:g}"] = hist["epochs"]
        if score < best_val - 1e-9:
            best_val, best_strength = score, float(strength)
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    net.eval()
    return {"strength": best_strength, "val_loss_base": base_val, "val_loss": best_val,
            "candidates": candidates, "epochs": epochs}


def _batched_loss(net: nn.Module, loss_fn: Callable, tensors: tuple, chunk: int) -> float:
    n = tensors[0].shape[0]
    total = 0.0
    for i in range(0, n, chunk):
        part = tuple(t[i:i + chunk] for t in tensors)
        total += float(loss_fn(net, part)) * part[0].shape[0]
    return total / max(n, 1)


def _progress(enabled: bool):  # noqa: ANN202
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import Progress

    prog = Progress(console=Console(stderr=True), transient=True)
    prog.start()
    return prog


def seed_torch(seed: int) -> None:
    """Seed torch's global generator (weight initialisation, dropout)."""
    torch.manual_seed(int(seed))


def to_tensor(x: np.ndarray | None) -> torch.Tensor | None:
    """float32 tensor of an array (``None`` stays ``None``)."""
    # numpy's cast then `from_numpy` (always a copy, like `torch.tensor`): the same rounding,
    # 1.6 µs instead of 4.7 µs for a (1, 5, 6) window — four such calls per filter step.
    return None if x is None else torch.from_numpy(np.array(x, dtype=np.float32))
