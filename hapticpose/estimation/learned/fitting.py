"""Fitting helpers shared by the torch models: optimiser settings, the training loop, seeding.

The loops train natively batched ensembles (`hapticpose.estimation.learned.batched`): the loss
functions return one loss per member.
"""

from __future__ import annotations

import dataclasses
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
                progress: bool = True, keep_epochs: np.ndarray | None = None) -> dict:
    """Minibatch Adam with early stopping per member on the validation loss.

    A natively batched ensemble trains as one module: ``loss_fn`` returns the (E,) member losses,
    their sum is minimised (each member's gradient is its own loss's), and each member keeps the
    weights of its own best validation epoch (its slice of every parameter, whose first axis is
    the member axis); training stops when every member has gone ``patience`` epochs without
    improving.

    Args:
        net: the network (trained in place).
        loss_fn: ``loss_fn(net, batch_tensors) -> (E,)`` member losses; batches are row slices
            of ``train``.
        train: tensors sharing their first dimension.
        val: validation tensors (same layout) or ``None`` (then the training loss decides).
        cfg: optimisation settings.
        seed: seeds the shuffle order (the caller seeds the weights).
        label: progress-bar label.
        progress: show a rich progress bar on stderr.
        keep_epochs: instead of early stopping, (E,) the epoch (0-based) after which each
            member keeps its weights (−1: its weights at the start); training runs to the
            largest and ``val`` may be ``None``.

    Returns:
        ``{"epochs": n, "best_epoch": [i per member], "best_val_loss": [per member],
        "train_loss": [per epoch], "val_loss": [per epoch, (E,) list]}``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    if keep_epochs is not None and int(np.max(keep_epochs)) < 0:
        return {"epochs": 0, "best_epoch": [int(k) for k in keep_epochs],
                "best_val_loss": [], "train_loss": [], "val_loss": []}
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    n = train[0].shape[0]
    params = [k for k, _ in net.named_parameters()]
    best = best_epoch = stale = None
    best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    hist: dict = {"train_loss": [], "val_loss": []}
    prog = _progress(progress)
    task = prog.add_task(label, total=cfg.epochs) if prog else None
    try:
        for epoch in range(cfg.epochs):
            net.train()
            perm = torch.randperm(n, generator=gen)
            if cfg.max_train_rows and n > cfg.max_train_rows:
                perm = perm[:cfg.max_train_rows]
            total, count = None, 0
            for i in range(0, perm.shape[0], cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                losses = loss_fn(net, tuple(t[idx] for t in train)).reshape(-1)
                opt.zero_grad(set_to_none=True)
                losses.sum().backward()
                opt.step()
                part = losses.detach() * idx.shape[0]
                total = part if total is None else total + part
                count += idx.shape[0]
            sched.step()
            train_loss = (total / max(count, 1)).double().numpy()
            hist["train_loss"].append(float(train_loss.mean()))
            net.eval()
            with torch.no_grad():
                score = (_batched_loss(net, loss_fn, val, 8192) if val is not None
                         else train_loss)
            hist["val_loss"].append(score.tolist())
            if best is None:
                best = np.full(score.shape, np.inf)
                best_epoch, stale = np.full(score.shape, -1), np.zeros(score.shape, int)
            if keep_epochs is not None:
                improved = np.asarray(keep_epochs) == epoch
                _keep_members(best_state, net.state_dict(), params, improved)
                best_epoch = np.where(improved, epoch, best_epoch)
                if epoch >= int(np.max(keep_epochs)):
                    break
                continue
            improved = score < best - 1e-6
            best = np.where(improved, score, best)
            best_epoch = np.where(improved, epoch, best_epoch)
            stale = np.where(improved, 0, stale + 1)
            if improved.any():
                _keep_members(best_state, net.state_dict(), params, improved)
            if prog:
                prog.update(task, advance=1, description=f"{label} val {score.mean():.4f}")
            if (stale >= cfg.patience).all():
                break
    finally:
        if prog:
            prog.stop()
    net.load_state_dict(best_state)
    net.eval()
    hist.update(epochs=len(hist["train_loss"]),
                best_epoch=[] if best_epoch is None else [int(b) for b in best_epoch],
                best_val_loss=[] if best is None else [float(b) if np.isfinite(b) else None
                                                       for b in best])
    return hist


def _keep_members(target: dict[str, torch.Tensor], state: dict[str, torch.Tensor],
                  params: list[str], members: np.ndarray) -> None:
    """Copy the ``members`` (bool (E,)) slices of ``params`` (and every buffer) into ``target``."""
    mask = torch.as_tensor(members)
    for k, v in state.items():
        if k in params and v.ndim and v.shape[0] == mask.shape[0]:
            target[k][mask] = v.detach()[mask]
        elif k not in params or mask.all():
            target[k] = v.detach().clone()


def fine_tune_network(net: nn.Module, loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                      train: tuple[torch.Tensor, ...], val: tuple[torch.Tensor, ...],
                      cfg: FitConfig, seed: int, strengths: Sequence[float]) -> list[dict]:
    """Fine-tune ``net``'s members with an L2 pull toward their current weights, chosen on ``val``.

    For each strength λ the network restarts from its current (base) weights θ₀ and each member
    minimises ``loss + λ · Σ (θ − θ₀)²`` over its own weights, with early stopping on the
    validation loss (without the penalty); each member keeps the candidate with its lowest
    validation loss, and the base weights are a candidate (λ = ∞), so fine-tuning never ends
    worse on ``val`` than the base.

    Args:
        net: a batched network (modified in place to each member's chosen candidate).
        loss_fn: ``loss_fn(net, batch) -> (E,)`` as in `fit_network`.
        train: tensors sharing their first dimension, fitted on.
        val: tensors sharing their first dimension, for early stopping and the choice
            (required).
        cfg: optimisation settings of every candidate.
        seed: seeds each candidate's shuffle order (the same for every λ).
        strengths: the λ candidates (> 0).

    Returns:
        one record per member: ``{"strength": λ or None (base kept), "val_loss_base",
        "val_loss", "candidates": {str(λ): val loss}, "epochs": {str(λ): epochs}}``.
    """
    params = [k for k, _ in net.named_parameters()]
    anchor = [p.detach().clone() for p in net.parameters()]
    base_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    net.eval()
    with torch.no_grad():
        base_val = _batched_loss(net, loss_fn, val, 8192)
    best_val, best_state = base_val.copy(), {k: v.clone() for k, v in base_state.items()}
    records = [{"strength": None, "val_loss_base": float(b), "val_loss": float(b),
                "candidates": {}, "epochs": {}} for b in base_val]
    for strength in strengths:
        net.load_state_dict(base_state)
        anchored = _anchored(loss_fn, anchor, float(strength))
        hist = fit_network(net, anchored, train, val, cfg, seed, progress=False)
        scores = np.array([np.inf if b is None else b for b in hist["best_val_loss"]])
        better = scores < best_val - 1e-9
        for i, rec in enumerate(records):
            rec["candidates"][f"{strength:g}"] = float(scores[i])
            rec["epochs"][f"{strength:g}"] = hist["epochs"]
            if better[i]:
                rec["strength"], rec["val_loss"] = float(strength), float(scores[i])
        best_val = np.where(better, scores, best_val)
        if better.any():
            _keep_members(best_state, net.state_dict(), params, better)
    net.load_state_dict(best_state)
    net.eval()
    return records


def fine_tune_episodes(net: nn.Module, loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                       tensors: Callable[[Sequence], tuple[torch.Tensor, ...]],
                       episodes: Sequence, validation: Sequence, folds: Sequence[tuple],
                       cfg: FitConfig, seed: int, strengths: Sequence[float]) -> list[dict]:
    """A component's fine-tuning on episodes.

    `fine_tune_network` on ``tensors(episodes)``, chosen on ``tensors(validation)``, or, given
    ``folds`` (``(fitted, validation)`` episode pairs), `fine_tune_network_folds` over their
    tensors.

    Returns:
        one record per member, as the function that ran returns them.
    """
    train = tensors(episodes)
    if folds:
        return fine_tune_network_folds(net, loss_fn, train,
                                       [(tensors(f), tensors(v)) for f, v in folds], cfg, seed,
                                       strengths)
    return fine_tune_network(net, loss_fn, train, tensors(validation), cfg, seed, strengths)


def _anchored(loss_fn: Callable[[nn.Module, tuple], torch.Tensor], anchor: list[torch.Tensor],
              strength: float) -> Callable[[nn.Module, tuple], torch.Tensor]:
    """``loss_fn`` plus, in training mode only, ``strength · Σ (θ − anchor)²`` per member."""
    def anchored(n: nn.Module, batch: tuple) -> torch.Tensor:
        loss = loss_fn(n, batch).reshape(-1)
        if n.training:  # the validation loss is the task's alone
            e = loss.shape[0]
            loss = loss + strength * sum(((p - a) ** 2).reshape(e, -1).sum(1)
                                         for p, a in zip(n.parameters(), anchor, strict=True))
        return loss
    return anchored


def fine_tune_network_folds(net: nn.Module,
                            loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                            train: tuple[torch.Tensor, ...],
                            folds: Sequence[tuple[tuple[torch.Tensor, ...],
                                                  tuple[torch.Tensor, ...]]],
                            cfg: FitConfig, seed: int, strengths: Sequence[float]
                            ) -> list[dict]:
    """`fine_tune_network` with the pull strength and the epoch count chosen by cross-validation.

    One held-out episode is too few to choose between fine-tuned candidates and the base: the
    candidate and the epoch that fit that one episode best win, whether or not they generalise.
    Here every candidate λ restarts from the base weights in each fold, trains the full
    ``cfg.epochs`` on the fold's training tensors and is scored on its validation tensors after
    every epoch; each member keeps the (λ, epoch) with the lowest validation loss averaged over
    the folds, provided it beats the base by more than one standard error of the fold-wise
    differences (the one-standard-error rule), or else the base weights. The chosen
    candidate is then trained on ``train`` for that many epochs (the same learning-rate
    schedule).

    Args:
        net: a batched network (modified in place to each member's chosen candidate).
        loss_fn: ``loss_fn(net, batch) -> (E,)`` as in `fit_network`.
        train: tensors of the final fit.
        folds: ``(fold_train, fold_val)`` tensor tuples (at least one).
        cfg: optimisation settings (``patience`` is not used: every fold runs every epoch).
        seed: seeds each run's shuffle order.
        strengths: the λ candidates (> 0).

    Returns:
        one record per member, as `fine_tune_network`'s, where ``val_loss_base``,
        ``val_loss`` and ``candidates`` are fold averages, ``epochs`` the chosen epoch count
        per λ, and ``folds`` the number of folds.
    """
    if not folds:
        raise ValueError("fine_tune_network_folds: at least one fold is needed")
    params = [k for k, _ in net.named_parameters()]
    anchor = [p.detach().clone() for p in net.parameters()]
    base_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    net.eval()
    with torch.no_grad():
        base_folds = np.array([_batched_loss(net, loss_fn, v, 8192) for _, v in folds])
    base_val = base_folds.mean(axis=0)
    full = dataclasses.replace(cfg, patience=cfg.epochs + 1)
    best_val = base_val.copy()
    best_epoch = np.full(base_val.shape, -1)
    records = [{"strength": None, "val_loss_base": float(b), "val_loss": float(b),
                "candidates": {}, "epochs": {}, "folds": len(folds)} for b in base_val]
    for strength in strengths:
        anchored = _anchored(loss_fn, anchor, float(strength))
        curves = []
        for fold_train, fold_val in folds:
            net.load_state_dict(base_state)
            hist = fit_network(net, anchored, fold_train, fold_val, full, seed, progress=False)
            curves.append(np.asarray(hist["val_loss"], dtype=float))      # (epochs, E)
        curve = np.mean(curves, axis=0)
        epoch = np.argmin(curve, axis=0)
        members = np.arange(curve.shape[1])
        score = curve[epoch, members]
        # the one-standard-error rule: the base (the most regularised candidate) is kept
        # unless a candidate beats it by more than the fold-to-fold error of the difference
        gain = np.array([c[epoch, members] for c in curves]) - base_folds       # (F, E)
        se = gain.std(axis=0, ddof=1) / np.sqrt(len(folds)) if len(folds) > 1 else 0.0
        better = (score < best_val - 1e-9) & (gain.mean(axis=0) + se < 0)
        for i, rec in enumerate(records):
            rec["candidates"][f"{strength:g}"] = float(score[i])
            rec["epochs"][f"{strength:g}"] = int(epoch[i]) + 1
            if better[i]:
                rec["strength"], rec["val_loss"] = float(strength), float(score[i])
        best_epoch = np.where(better, epoch, best_epoch)
        best_val = np.where(better, score, best_val)
    final = {k: v.clone() for k, v in base_state.items()}
    chosen = [rec["strength"] for rec in records]
    for strength in sorted({s for s in chosen if s is not None}):
        members = np.array([s == strength for s in chosen])
        net.load_state_dict(base_state)
        fit_network(net, _anchored(loss_fn, anchor, strength), train, None, full, seed,
                    progress=False, keep_epochs=np.where(members, best_epoch, -1))
        _keep_members(final, net.state_dict(), params, members)
    net.load_state_dict(final)
    net.eval()
    return records


def _batched_loss(net: nn.Module, loss_fn: Callable, tensors: tuple, chunk: int) -> np.ndarray:
    """(E,) member losses over ``tensors`` in row chunks."""
    n = tensors[0].shape[0]
    total = None
    for i in range(0, n, chunk):
        part = tuple(t[i:i + chunk] for t in tensors)
        loss = loss_fn(net, part).reshape(-1).double() * part[0].shape[0]
        total = loss if total is None else total + loss
    if total is None:
        return np.full(1, np.inf)
    return (total / max(n, 1)).numpy()


def _progress(enabled: bool):  # noqa: ANN202
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import Progress

    prog = Progress(console=Console(stderr=True), transient=True)
    prog.start()
    return prog


def seed_torch(seed: int) -> None:
    """Seed torch's global generator (dropout; `batched.init_members` seeds the weights)."""
    torch.manual_seed(int(seed))


def to_tensor(x: np.ndarray | None) -> torch.Tensor | None:
    """float32 tensor of an array (``None`` stays ``None``)."""
    # numpy's cast then `from_numpy` (always a copy, like `torch.tensor`): the same rounding,
    # 1.6 µs instead of 4.7 µs for a (1, 5, 6) window — four such calls per filter step.
    return None if x is None else torch.from_numpy(np.array(x, dtype=np.float32))
