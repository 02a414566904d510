"""The calibration's surrogate: the exact Kalman filter / RTS smoother of the fusion model.

It is run for many candidate parameters and episodes at once (numpy, batched).

Every (axis, glance mode, episode) of a calibration problem is one row of `StackedArrays`; with a
diagonal critic and motion covariance the axes decouple, so `kalman_rows` runs the per-axis
recursions of every row under every candidate ``(m, q, ρ, ρ_c, τ)`` in a handful of elementwise
operations per step, and `row_log_likelihood` / `axis_nees` / `episode_nees` score them. The
tests check it against an independent Kalman/RTS and against the GTSAM smoother and fixed-lag
smoother at the same parameters.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.errors import HapticposeError
from hapticpose.estimation.fusion import EpisodeArrays, FusionConfig, prepare_arrays
from hapticpose.estimation.start_prior import DIFFUSE_VARIANCE


class CalibrationError(HapticposeError):
    """Calibration cannot be fitted (no labelled episodes, wrong feature set, …)."""


@dataclass(frozen=True)
class StackedArrays:
    """Every (axis, glance mode, episode) of a calibration problem as one row, padded to T.

    Attributes:
        z: (R, T) measurements (NaN: missing or padding).
        r: (R, T) critic variances (unscaled).
        delta: (R, T) motion prior into row t (row 0: 0).
        q: (R, T) its variance (unscaled, gap-inflated; row 0: 0).
        dt: (R, T) time since the previous row, s (row 0: 0).
        truth: (R, T) true value (θ: wrapped).
        valid: (R, T) bool, real rows (not padding).
        axis: (R,) 0, 1, 2 for x, y, θ.
        glance: (R,) bool, whether the true value of row 0 is fused as a prior.
        glance_value: (R,) that value (θ on the measurements' unwrapped branch).
        glance_var: (R,) its variance.
        first: (R,) index of the first usable measurement.
        episode: (R,) index of the row's episode.
        spread: (R, T) Γ's members' position spread [mm] (NaN: missing or padding), or None
            when Γ is not an ensemble (`ModelSet.member_spread`).
        prior: (R,) bool, whether a row without the glance starts from the set's start prior
            (`hapticpose.estimation.start_prior`; then ``glance_value`` / ``glance_var`` hold
            that prior), or None when no row does.
    """

    z: np.ndarray
    r: np.ndarray
    delta: np.ndarray
    q: np.ndarray
    dt: np.ndarray
    truth: np.ndarray
    valid: np.ndarray
    axis: np.ndarray
    glance: np.ndarray
    glance_value: np.ndarray
    glance_var: np.ndarray
    first: np.ndarray
    episode: np.ndarray
    spread: np.ndarray | None = None
    prior: np.ndarray | None = None
    # `kalman_rows`' parameter-free entry layouts, per number of candidates (a search
    # evaluates the same rows many times); `subset` and `dataclasses.replace` start afresh
    _layouts: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.z.shape[0])

    def subset(self, rows: np.ndarray) -> StackedArrays:
        """The rows selected by a (R,) bool mask, trimmed to their longest length."""
        T = int(self.valid[rows].sum(axis=1).max())
        return StackedArrays(**{k: (None if v is None else v[rows][:, :T] if v.ndim == 2
                                    else v[rows])
                                for k, v in self.__dict__.items() if k != "_layouts"})


def axis_rows(arrays: EpisodeArrays) -> tuple[dict[str, np.ndarray], int]:
    """One episode's prepared arrays as its three per-axis rows (x, y, θ).

    Returns:
        ``({"z", "r", "delta", "q", "dt"}: (3, T) each, first)``: measurements, critic
        variances, the motion prior into each row and its variance, the time since the previous
        row (``delta``, ``q``, ``dt`` are 0 at row 0); ``first`` is the first row with a usable
        measurement (0 when none).
    """
    T = len(arrays)
    rows = {"z": arrays.z.T.copy(), "r": np.stack([arrays.R[:, a, a] for a in range(3)]),
            "delta": np.zeros((3, T)), "q": np.zeros((3, T)), "dt": np.zeros((3, T))}
    rows["delta"][:, 1:] = arrays.delta.T
    rows["q"][:, 1:] = np.stack([arrays.Q[:, a, a] for a in range(3)])
    rows["dt"][:, 1:] = arrays.gaps * arrays.dt_s
    ok = np.isfinite(arrays.z).all(axis=1)
    return rows, int(np.argmax(ok)) if ok.any() else 0


def stacked_arrays(models: Any, episodes: Sequence[Episode], glance_modes: Sequence[bool],
                   glance_sigma: Sequence[float], theta_floor: bool | None = None,
                   member_spread: bool = True) -> StackedArrays:
    """The calibration rows of labelled episodes, the models evaluated once per episode.

    Args:
        models: the ``ModelSet``.
        episodes: labelled episodes.
        glance_modes: the glance modes to stack (False: none; True: the true first pose).
        glance_sigma: (3,) glance standard deviation per axis [mm, mm, rad].
        theta_floor: floor θ's variance at Γ's own spread or not (`ModelSet.measure_with`);
            None: as the set says (`ModelSet.measure`).
        member_spread: also evaluate Γ's members' spread (`spread`) where Γ is an ensemble;
            False leaves it None (another pass of Γ over every episode).

    Raises:
        CalibrationError: an episode has no true pose.
    """
    unit = FusionConfig()
    per_ep, spreads = [], []
    for ep in episodes:
        if ep.pose is None:
            raise CalibrationError(f"{ep.source or ep.name}: calibration needs the true pose")
        g = ep.pose[0] if models.feature_set.glance else None
        z, R = models.measure(ep.features, g) if theta_floor is None else \
            models.measure_with(ep.features, g, theta_floor=theta_floor)
        if len(ep) > 1:
            delta, Q = models.motion(ep.features, ep.action, g)
        else:
            delta, Q = np.zeros((0, 3)), np.zeros((0, 3, 3))
        per_ep.append((prepare_arrays(z, R, delta, Q, ep.time, unit), ep.pose))
        if member_spread and getattr(models, "has_member_spread", False):
            spreads.append(models.member_spread(ep.features, g))
    T = max(len(a) for a, _ in per_ep)
    per_axis = [axis_rows(a) for a, _ in per_ep]
    rows = [(axis, mode, e, a, pose) for axis in range(3) for mode in glance_modes
            for e, (a, pose) in enumerate(per_ep)]
    n = len(rows)
    out = {k: np.zeros((n, T)) for k in ("r", "delta", "q", "dt", "truth")}
    out["r"][:] = 1.0
    z = np.full((n, T), np.nan)
    valid = np.zeros((n, T), dtype=bool)
    axis_ = np.zeros(n, dtype=np.int64)
    glance = np.zeros(n, dtype=bool)
    gval = np.zeros(n)
    gvar = np.ones(n)
    first = np.zeros(n, dtype=np.int64)
    episode = np.array([row[2] for row in rows], dtype=np.int64)
    spread = np.full((n, T), np.nan) if spreads else None
    for i, (axis, mode, e, a, pose) in enumerate(rows):
        k = len(a)
        of_axis, first[i] = per_axis[e]
        z[i, :k] = of_axis["z"][axis]
        if spread is not None:
            spread[i, :k] = np.where(np.isfinite(of_axis["z"][axis]), spreads[e], np.nan)
        for key in ("r", "delta", "q", "dt"):
            out[key][i, :k] = of_axis[key][axis]
        out["truth"][i, :k] = pose[:, axis]
        valid[i, :k] = True
        axis_[i], glance[i] = axis, mode
        gvar[i] = float(glance_sigma[axis]) ** 2
        gval[i] = pose[0, axis]
        if axis == 2 and np.isfinite(a.z).all(axis=1).any():
            gval[i] = a.z[first[i], 2] + wrap_angle(pose[0, 2] - a.z[first[i], 2])
    return StackedArrays(z=z, valid=valid, axis=axis_, glance=glance, glance_value=gval,
                         glance_var=gvar, first=first, episode=episode, spread=spread, **out)


def with_start_priors(arrays: StackedArrays, hashes: Sequence[str],
                      priors: Mapping[str, tuple[np.ndarray, np.ndarray]],
                      axes: Sequence[bool] = (True, True, True)) -> StackedArrays:
    """A copy whose rows without the glance start from their episode's start prior.

    Args:
        arrays: the stacked rows (`stacked_arrays`).
        hashes: (E,) content hash of each episode index of ``arrays``.
        priors: content hash → (mean (3,), variance (3,)) (`start_prior.cross_fitted_priors`);
            an episode without one keeps a diffuse first pose.
        axes: (3,) the axes the prior is put on (the others stay diffuse).
    """
    prior = np.zeros(len(arrays), dtype=bool)
    value, var = arrays.glance_value.copy(), arrays.glance_var.copy()
    for i in np.flatnonzero(~arrays.glance):
        axis = int(arrays.axis[i])
        start = priors.get(hashes[int(arrays.episode[i])]) if axes[axis] else None
        if start is None:
            continue
        prior[i] = True
        value[i], var[i] = float(start[0][axis]), float(start[1][axis])
        first_z = arrays.z[i, int(arrays.first[i])]
        if axis == 2 and np.isfinite(first_z):   # θ on the measurements' branch
            value[i] = first_z + wrap_angle(value[i] - first_z)
    return replace(arrays, glance_value=value, glance_var=var,
                   prior=prior if prior.any() else None)


@dataclass(frozen=True)
class _Layout:
    """Every (row, candidate) pair of a `kalman_rows` call as one entry, rows longest first.

    The parameter-free inputs for P candidates.

    Entries are row-major (a row's P candidates side by side) over the rows sorted by how many
    steps they use, so the entries still running at step t are a prefix ``[:active[t]]``: past
    its last measurement or motion a row's recursion is the identity, and it is not computed.

    Attributes:
        order: (R,) the rows in entry order.
        active: (T,) entries running at step t.
        axis: (R,) each entry-ordered row's axis.
        z, ok, scored, r, delta, q, dt: (T, N) per step, contiguous, N = R·P (``z`` is 0 where
            not ``ok``).
        first, x0, var0: (N,) per entry.
    """

    order: np.ndarray
    active: np.ndarray
    z: np.ndarray
    ok: np.ndarray
    scored: np.ndarray
    r: np.ndarray
    delta: np.ndarray
    q: np.ndarray
    dt: np.ndarray
    axis: np.ndarray
    first: np.ndarray
    x0: np.ndarray
    var0: np.ndarray


@dataclass(frozen=True)
class _Entries:
    """A `_Layout` and the candidates' parameters applied to it ((T, N) per step; c0 (N,))."""

    lay: _Layout
    motion_var: np.ndarray
    phi: np.ndarray
    white: np.ndarray
    bias_var: np.ndarray
    c0: np.ndarray


def _layout(arrays: StackedArrays, P: int) -> _Layout:
    """`arrays` laid out as the entries of P candidates (computed once per arrays and P)."""
    if P in arrays._layouts:
        return arrays._layouts[P]
    R_, T = arrays.z.shape
    used = (np.isfinite(arrays.z) | (arrays.delta != 0) | (arrays.q != 0) | (arrays.dt != 0))
    length = np.where(used.any(axis=1), T - np.argmax(used[:, ::-1], axis=1), 1)
    order = np.argsort(-length, kind="stable")

    def steps(a: np.ndarray) -> np.ndarray:                   # (R, T) → (T, N)
        return np.ascontiguousarray(np.repeat(a[order].T, P, axis=1))

    def per_entry(v: np.ndarray) -> np.ndarray:                # (R,) → (N,)
        return np.repeat(v[order], P)

    z = steps(arrays.z)
    ok = np.isfinite(z)
    first = per_entry(arrays.first)
    # a row starts from a known first pose with the glance or with the start prior
    glance = per_entry(arrays.glance if arrays.prior is None else arrays.glance | arrays.prior)
    layout = _Layout(
        order=order, active=P * (length[order][None, :] > np.arange(T)[:, None]).sum(axis=1),
        z=np.where(ok, z, 0.0), ok=ok,
        # the first update of a row without a glance has a diffuse S: no information
        scored=ok & ((np.arange(T)[:, None] > first[None]) | glance[None]),
        r=steps(arrays.r), delta=steps(arrays.delta), q=steps(arrays.q), dt=steps(arrays.dt),
        axis=arrays.axis[order], first=first,
        x0=np.where(glance, per_entry(arrays.glance_value), 0.0),
        var0=np.where(glance, per_entry(arrays.glance_var), DIFFUSE_VARIANCE))
    arrays._layouts[P] = layout
    return layout


def _entries(arrays: StackedArrays, params: np.ndarray) -> _Entries:
    """The per-step inputs of every (row, candidate) entry of ``params`` (P, 3, 5)."""
    P = params.shape[0]
    lay = _layout(arrays, P)
    N = lay.z.shape[1]
    per = params[:, lay.axis, :].transpose(1, 0, 2).reshape(N, 5)
    m, q, rho, rho_c, tau = (per[:, i] for i in range(5))
    return _Entries(
        lay=lay, motion_var=q[None] * lay.q, phi=np.exp(-lay.dt / tau[None]),
        white=((1.0 - rho - rho_c) * m)[None] * lay.r, bias_var=(rho * m)[None] * lay.r,
        c0=rho_c * m * lay.r[lay.first, np.arange(N)])


def _predict(st: tuple, en: _Entries, t: int | slice, n: int) -> tuple:
    """The prediction into step t of the first n entries' filtered state at t − 1.

    ``t`` may be a slice of steps, the state entries then (steps, N) arrays (`_lookahead`).
    """
    xs, xd, xk, a, b, c, d, e, f = (v[..., :n] for v in st)
    ph = en.phi[t, :n]
    ps = 1.0 - ph
    return (xs + en.lay.delta[t, :n], ph * xd + ps * xk, xk, a + en.motion_var[t, :n],
            ph * b + ps * c, c,
            ph * ph * d + 2.0 * ph * ps * e + ps * ps * f + en.bias_var[t, :n] * (1.0 - ph * ph),
            ph * e + ps * f, f)


def kalman_rows(arrays: StackedArrays, params: np.ndarray, *, smooth: bool,
                lookahead: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact Kalman filter (or RTS smoother) of every row for many candidate parameters.

    The state is (s, d, κ): pose, total bias, episode-constant bias. Its symmetric covariance is
    kept as its six entries, each an (N,) array over rows × candidates, so a step is a handful
    of elementwise operations (the RTS gain's 3 × 3 inverse in closed form). Steps past a row's
    last measurement or motion leave its estimate as it is and are skipped.

    Args:
        arrays: R stacked rows padded to T steps.
        params: (P, 3, 5) candidates: per axis ``(m, q, ρ, ρ_c, τ)``.
        smooth: the RTS smoother's marginals instead of the filter's.
        lookahead: with ``smooth``, each step's marginal given the measurements and motion up
            to that many steps after it (the fixed-lag smoother read at that delay; ``None``:
            every step of the row, the RTS smoother's).

    Returns:
        ``(mean (P, R, T), var (P, R, T), innovation² / S (P, R, T) — NaN where no update,
        innovation log-likelihood summed per row (P, R))``.
    """
    params = np.asarray(params, dtype=np.float64)
    P = params.shape[0]
    R_, T = arrays.z.shape
    N = P * R_
    en = _entries(arrays, params)
    lay = en.lay
    st = [lay.x0.copy(), np.zeros(N), np.zeros(N), lay.var0.copy(), np.zeros(N), np.zeros(N),
          en.c0 + en.bias_var[0], en.c0.copy(), en.c0.copy()]
    mean = np.empty((T, N))
    var = np.empty((T, N))
    nis = np.full((T, N), np.nan)
    innov_ll = np.zeros(N)
    if lookahead is not None and (not smooth or lookahead < 0):
        raise ValueError("lookahead needs smooth=True and must be >= 0 steps")
    # the filtered states, for the RTS pass (zeros past a row's end: never read there)
    kept = np.zeros((T, 9, N)) if smooth else None
    for t in range(T):
        n = int(lay.active[t])
        if t > 0:
            for v, new in zip(st, _predict(st, en, t, n), strict=True):
                v[:n] = new
        ok = lay.ok[t, :n]
        if ok.any():
            xs, xd, xk, a, b, c, d, e, f = (v[:n] for v in st)
            hs, hd, hk = a + b, b + d, c + e
            S = hs + hd + en.white[t, :n]
            okf = ok.astype(np.float64)
            innov = (lay.z[t, :n] - xs - xd) * okf
            w = okf / S
            g = innov * w
            updated = (xs + hs * g, xd + hd * g, xk + hk * g,
                       a - hs * hs * w, b - hs * hd * w, c - hs * hk * w,
                       d - hd * hd * w, e - hd * hk * w, f - hk * hk * w)
            for v, new in zip(st, updated, strict=True):
                v[:n] = new
            nis[t, :n][ok] = innov[ok] ** 2 / S[ok]
            innov_ll[:n] += np.where(lay.scored[t, :n],
                                     -0.5 * (innov * g + np.log(2.0 * np.pi * S)), 0.0)
        mean[t], var[t] = st[0], st[3]
        if kept is not None:
            for k, v in enumerate(st):
                kept[t, k, :n] = v[:n]
    if kept is not None:
        filtered = (mean.copy(), var.copy()) if lookahead is not None else None
        _rts(kept, en, mean, var)
        if filtered is not None:
            _lookahead(kept, en, mean, var, filtered, lookahead)

    def rows_last(a: np.ndarray) -> np.ndarray:               # (T, N) → (P, R, T)
        out = np.empty((P, R_, T))
        out[:, lay.order, :] = a.reshape(T, R_, P).transpose(2, 1, 0)
        return out

    row_ll = np.empty((P, R_))
    row_ll[:, lay.order] = innov_ll.reshape(R_, P).T
    return rows_last(mean), np.maximum(rows_last(var), 1e-300), rows_last(nis), row_ll


def _rts(kept: np.ndarray, en: _Entries, mean: np.ndarray, var: np.ndarray) -> None:
    """RTS pass over the filtered states ``kept`` (T, 9, N).

    Writes the running entries' smoothed marginals into ``mean`` and ``var`` (T, N) in place (the
    others keep their last filtered value, which is their smoothed one).
    """
    T = kept.shape[0]
    sx = kept[T - 1, :3].copy()
    sc = kept[T - 1, 3:].copy()
    for t in range(T - 2, -1, -1):
        n, n_ends = int(en.lay.active[t + 1]), int(en.lay.active[t])
        # entries whose last step is t start from their filtered state there
        sx[:, n:n_ends] = kept[t, :3, n:n_ends]
        sc[:, n:n_ends] = kept[t, 3:, n:n_ends]
        if n:
            sx[:, :n], sc[:, :n] = _rts_step(kept[t, :3, :n], kept[t, 3:, :n],
                                             _predict(kept[t], en, t + 1, n),
                                             en.phi[t + 1, :n], sx[:, :n], sc[:, :n])
        mean[t, :n_ends], var[t, :n_ends] = sx[0, :n_ends], sc[0, :n_ends]


def _rts_step(fx: np.ndarray, fc: np.ndarray, pred: tuple, ph: np.ndarray,
              sx: np.ndarray, sc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One backward RTS step.

    The filtered state (fx (3, …), fc (6, …)) at t, its prediction ``pred`` into t + 1 and the
    smoothed state (sx, sc) at t + 1 → the smoothed state at t.
    """
    px, pc = pred[:3], pred[3:]
    ps = 1.0 - ph
    fa, fb, fcc, fd, fe, ff = fc
    # M = C_f Fᵀ: its columns are C_f times the rows of F
    M = ((fa, ph * fb + ps * fcc, fcc),
         (fb, ph * fd + ps * fe, fe),
         (fcc, ph * fe + ps * ff, ff))
    G = _times_sym_inverse(M, pc)
    dx0, dx1, dx2 = (sx[i] - px[i] for i in range(3))
    new_x = np.stack([fx[i] + (G[i][0] * dx0 + G[i][1] * dx1 + G[i][2] * dx2)
                      for i in range(3)])
    return new_x, fc + _sandwich(G, [sc[k] - pc[k] for k in range(6)])


def _lookahead(kept: np.ndarray, en: _Entries, mean: np.ndarray, var: np.ndarray,
               filtered: tuple[np.ndarray, np.ndarray], L: int) -> None:
    """Overwrite ``mean``, ``var`` (T, N), the RTS marginals, with the L-step lookahead ones.

    A step's lookahead marginal is its marginal given the rows up to L steps after it.

    Every step t whose row runs on past t + L gets an L-step backward RTS pass that starts from
    the filtered state at t + L; the passes of all steps run side by side (each iteration
    moves every pass one step back: slices, no per-step loop). Steps within L of their row's
    end see the whole row: their RTS marginal stands.
    """
    T, _, N = kept.shape
    if L == 0:
        mean[:], var[:] = filtered
        return
    Tt = T - L
    if Tt <= 0:
        return
    last = (en.lay.active[:, None] > np.arange(N)[None, :]).sum(axis=0) - 1   # (N,)
    band = (np.arange(Tt)[:, None] + L) < last[None, :]                       # (Tt, N)
    if not band.any():
        return
    sx = kept[L:T, :3].transpose(1, 0, 2).copy()                             # (3, Tt, N)
    sc = kept[L:T, 3:].transpose(1, 0, 2).copy()                             # (6, Tt, N)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for k in range(1, L + 1):
            now, nxt = slice(L - k, T - k), slice(L - k + 1, T - k + 1)
            f = kept[now].transpose(1, 0, 2)                                 # (9, Tt, N)
            pred = _predict(tuple(f), en, nxt, N)
            sx, sc = _rts_step(f[:3], f[3:], pred, en.phi[nxt, :N], sx, sc)
    mean[:Tt] = np.where(band, sx[0], mean[:Tt])
    var[:Tt] = np.where(band, sc[0], var[:Tt])


def _times_sym_inverse(M: tuple, S: np.ndarray) -> list[list[np.ndarray]]:
    """M S⁻¹ for 3 × 3 M (rows of (N,) arrays) and symmetric S (six (N,) entries)."""
    A, B, C, D, E, F = S
    i00, i01, i02 = D * F - E * E, C * E - B * F, B * E - C * D
    i11, i12, i22 = A * F - C * C, B * C - A * E, A * D - B * B
    det = A * i00 + B * i01 + C * i02
    inv = ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))
    return [[(M[i][0] * inv[0][j] + M[i][1] * inv[1][j] + M[i][2] * inv[2][j]) / det
             for j in range(3)] for i in range(3)]


def _sandwich(G: list[list[np.ndarray]], S: np.ndarray) -> np.ndarray:
    """G S Gᵀ as six entries, for symmetric S given as six (N,) entries."""
    a, b, c, d, e, f = S
    full = ((a, b, c), (b, d, e), (c, e, f))
    GS = [[G[i][0] * full[0][j] + G[i][1] * full[1][j] + G[i][2] * full[2][j]
           for j in range(3)] for i in range(3)]
    out = [GS[i][0] * G[j][0] + GS[i][1] * G[j][1] + GS[i][2] * G[j][2]
           for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    return np.stack(out)


def truth_error(arrays: StackedArrays, mean: np.ndarray) -> np.ndarray:
    """Estimates (…, R, T) minus the truth, the θ rows' error wrapped."""
    err = mean - arrays.truth
    theta = arrays.axis == 2
    err[..., theta, :] = wrap_angle(err[..., theta, :])
    return err


def _truth_log_likelihood(arrays: StackedArrays, err: np.ndarray, var: np.ndarray
                          ) -> np.ndarray:
    """Gaussian log-likelihood (…, R, T) of errors under variances, 0 on padding steps."""
    return np.where(arrays.valid, -0.5 * (err ** 2 / var + np.log(2.0 * np.pi * var)), 0.0)


def row_log_likelihood(arrays: StackedArrays, mean: np.ndarray, var: np.ndarray
                       ) -> np.ndarray:
    """(P, 3) Gaussian log-likelihood of the truth summed per axis over valid steps (θ wrapped).

    Args:
        arrays: the stacked rows.
        mean: (P, R, T) estimates.
        var: (P, R, T) their variances.
    """
    ll = _truth_log_likelihood(arrays, truth_error(arrays, mean), var)
    return axis_sums(arrays, ll.sum(axis=2))


def episode_log_likelihood(arrays: StackedArrays, mean: np.ndarray, var: np.ndarray
                           ) -> np.ndarray:
    """(E,) log-likelihood of the truth per episode, all axes and glance modes (θ wrapped).

    Each axis's variances are taken under their best common scale (the mean of e²/var over its
    rows).

    The scale is what the residual scale fits afterwards; profiling it out compares estimates
    by their error and by how well their variances rank it, not by a level fitted for another
    horizon (`hapticpose.estimation.calibration.choose_lookahead`).

    Args:
        arrays: the stacked rows.
        mean: (R, T) estimates.
        var: (R, T) their variances.
    """
    err = truth_error(arrays, mean)
    ratio = np.where(arrays.valid, err ** 2 / var, 0.0)
    scale = np.ones(len(arrays))
    for axis in range(3):
        rows = arrays.axis == axis
        n = int(arrays.valid[rows].sum())
        if n:
            scale[rows] = max(float(ratio[rows].sum()) / n, 1e-12)
    ll = _truth_log_likelihood(arrays, err, var * scale[:, None])
    out = np.zeros(int(arrays.episode.max()) + 1)
    np.add.at(out, arrays.episode, ll.sum(axis=1))
    return out


def axis_episode_log_likelihood(arrays: StackedArrays, mean: np.ndarray, var: np.ndarray,
                                axis: int) -> np.ndarray:
    """(E,) log-likelihood of the truth per episode on one axis's rows (θ wrapped).

    Every glance mode; ``mean`` and ``var`` are (R, T).
    """
    ll = _truth_log_likelihood(arrays, truth_error(arrays, mean), var).sum(axis=1)
    rows = arrays.axis == axis
    out = np.zeros(int(arrays.episode.max()) + 1)
    np.add.at(out, arrays.episode[rows], ll[rows])
    return out


def axis_sums(arrays: StackedArrays, per_row: np.ndarray) -> np.ndarray:
    """(P, R) per-row values summed per axis → (P, 3)."""
    return np.stack([per_row[:, arrays.axis == a].sum(axis=1) for a in range(3)], axis=1)


def axis_nees(arrays: StackedArrays, params: np.ndarray, smooth: bool) -> np.ndarray:
    """(3,) mean normalised squared error e²/var per axis over the valid steps."""
    per_ep = episode_nees(arrays, params, smooth)
    steps = episode_steps(arrays)
    return np.where(steps > 0, per_ep * steps, 0.0).sum(axis=1) / np.maximum(steps.sum(axis=1), 1)


def episode_steps(arrays: StackedArrays) -> np.ndarray:
    """(3, E) valid steps per axis and episode (all glance modes together)."""
    E = int(arrays.episode.max()) + 1
    out = np.zeros((3, E))
    np.add.at(out, (arrays.axis, arrays.episode), arrays.valid.sum(axis=1))
    return out


def episode_nees(arrays: StackedArrays, params: np.ndarray, smooth: bool) -> np.ndarray:
    """(3, E) mean normalised squared error per axis and episode (NaN: episode absent)."""
    mean, var, _, _ = kalman_rows(arrays, params[None], smooth=smooth)
    err = truth_error(arrays, mean[0])
    ratio = np.where(arrays.valid, err ** 2 / var[0], 0.0).sum(axis=1)
    E = int(arrays.episode.max()) + 1
    total = np.zeros((3, E))
    np.add.at(total, (arrays.axis, arrays.episode), ratio)
    steps = episode_steps(arrays)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(steps > 0, total / steps, np.nan)


__all__ = ["CalibrationError", "StackedArrays", "axis_episode_log_likelihood", "axis_nees",
           "axis_rows", "axis_sums",
           "episode_log_likelihood", "episode_nees", "episode_steps", "kalman_rows",
           "row_log_likelihood", "stacked_arrays", "truth_error"]
