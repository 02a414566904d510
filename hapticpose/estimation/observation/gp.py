"""Γ as a local Gaussian process: RBF + noise kernel fit on the 100 nearest training rows.

As in the paper, each query is answered by a GP conditioned only on its k nearest training
neighbours (k = 100). The kernel's hyperparameters (ARD length scales, signal and noise variance)
are fitted once by scikit-learn's marginal-likelihood optimiser on a random subsample; the
neighbour search runs in the length-scaled space, so "nearest" means nearest under the kernel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.base import WindowObservationModel
from hapticpose.estimation.observation.neural import encode_glance
from hapticpose.estimation.observation.windows import (
    PoseCoder,
    episode_glances,
    episode_poses,
    episode_windows,
)


@dataclass
class LocalGPConfig:
    """Settings of the local GP.

    Attributes:
        neighbours: k nearest training rows per query.
        rows: how many of the window's last rows are inputs (1 = the current row, as the paper).
        hyper_rows: subsample size for the hyperparameter fit.
        chunk: queries solved together (memory ≈ chunk × k² × 8 bytes).
        glance_input: feed the glance to the kernel as well (sets 8, 9). Off by default: the
            glance is constant within an episode, so the marginal likelihood gives it a short
            length scale that tells training episodes apart; on a new episode the neighbours
            are then chosen by glance and the prediction collapses towards the glance (cyl30
            set 9, seed-0 split, test role: 19.5 mm). With it off, the GP predicts the pose
            relative to the glance from the haptic features only (validation 5.65 mm).
    """

    neighbours: int = 100
    rows: int = 1
    hyper_rows: int = 1500
    chunk: int = 512
    glance_input: bool = False


def local_gp_predict(queries: np.ndarray, train_x: np.ndarray, train_y: np.ndarray,
                     tree, signal_var: float, noise_var: float, neighbours: int,
                     chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and latent variance of a unit-length-scale RBF GP on the k nearest rows.

    Args:
        queries: (N, d) inputs already divided by the length scales.
        train_x: (M, d) training inputs in the same space.
        train_y: (M, o) zero-mean training targets.
        tree: a `scipy.spatial.cKDTree` over ``train_x``.
        signal_var: kernel signal variance.
        noise_var: kernel noise variance.
        neighbours: k.
        chunk: queries per batched solve.

    Returns:
        ``(mean (N, o), var (N,))``.
    """
    with _one_blas_thread():
        return _local_gp_predict(queries, train_x, train_y, tree, signal_var, noise_var,
                                 neighbours, chunk)


_BLAS: list = []


def _one_blas_thread():  # noqa: ANN202
    """A context limiting BLAS to one thread.

    Its 100 × 100 solves gain nothing from threads, and on a shared machine OpenBLAS's waiting
    threads slow a query down by an order of magnitude.
    """
    import contextlib

    import scipy.linalg  # noqa: F401  (load scipy's BLAS before the controller looks)
    try:  # a dependency of scikit-learn, which the GP needs anyway
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover
        return contextlib.nullcontext()
    if not _BLAS:
        _BLAS.append(ThreadpoolController())
    return _BLAS[0].limit(limits=1, user_api="blas")


def _local_gp_predict(queries: np.ndarray, train_x: np.ndarray, train_y: np.ndarray,
                      tree, signal_var: float, noise_var: float, neighbours: int,  # noqa: ANN001
                      chunk: int) -> tuple[np.ndarray, np.ndarray]:
    k = min(neighbours, train_x.shape[0])
    means, vars_ = [], []
    for i in range(0, queries.shape[0], chunk):
        q = queries[i:i + chunk]
        _, idx = tree.query(q, k=k)
        idx = idx.reshape(q.shape[0], k)
        xn = train_x[idx]                                   # (n, k, d)
        yn = train_y[idx]                                   # (n, k, o)
        sq = np.sum(xn ** 2, -1)
        d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * np.einsum("nid,njd->nij", xn, xn)
        kmat = signal_var * np.exp(-0.5 * np.maximum(d2, 0.0))
        kmat[:, np.arange(k), np.arange(k)] += noise_var
        kstar = signal_var * np.exp(-0.5 * np.sum((xn - q[:, None, :]) ** 2, -1))  # (n, k)
        chol = np.linalg.cholesky(kmat)
        rhs = np.concatenate([yn, kstar[:, :, None]], axis=-1)
        sol = _chol_solve(chol, rhs)
        means.append(np.einsum("nk,nko->no", kstar, sol[:, :, :-1]))
        vars_.append(np.maximum(signal_var - np.einsum("nk,nk->n", kstar, sol[:, :, -1]), 0.0))
    if not means:
        return np.zeros((0, train_y.shape[1])), np.zeros(0)
    return np.concatenate(means), np.concatenate(vars_)


def _chol_solve(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    out = np.empty_like(rhs)
    for n in range(chol.shape[0]):
        y = solve_triangular(chol[n], rhs[n], lower=True, check_finite=False)
        out[n] = solve_triangular(chol[n].T, y, lower=False, check_finite=False)
    return out


class LocalGPObservationModel(WindowObservationModel):
    """Local GP backend (k = 100 neighbours, RBF-ARD + white noise)."""

    backend = "gp"

    def __init__(self, feature_set: FeatureSet, window: int = 5,
                 config: LocalGPConfig | None = None):
        super().__init__(feature_set, window)
        self.config = config or LocalGPConfig()
        if not 1 <= self.config.rows <= self.window:
            raise ValueError(f"gp rows must be in 1..{self.window}")
        self._x_scaler: Standardizer | None = None
        self._y_scaler: Standardizer | None = None
        self.coder: PoseCoder | None = None
        self.length_scale: np.ndarray | None = None
        self.signal_var = 1.0
        self.noise_var = 0.1
        self._train_x: np.ndarray | None = None
        self._train_y: np.ndarray | None = None
        self._tree = None

    def _inputs(self, windows: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
        cols = list(self.feature_set.columns)
        x = windows[:, -self.config.rows:, :][:, :, cols].reshape(windows.shape[0], -1)
        if glance is not None and self.config.glance_input:
            x = np.column_stack([x, encode_glance(glance)])
        return x

    def _fit(self, episodes: list[Episode], validation: list[Episode], seed: int,
             progress: bool) -> None:
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        windows = episode_windows(episodes, self.window)
        glance = episode_glances(episodes) if self.feature_set.glance else None
        target = self._targets(episode_poses(episodes), glance)
        x = self._inputs(windows, glance)
        self._x_scaler = Standardizer.fit(x)
        self.coder = PoseCoder.fit(target)
        y = self.coder.encode(target)
        self._y_scaler = Standardizer.fit(y)
        xs, ys = self._x_scaler.transform(x), self._y_scaler.transform(y)
        rng = np.random.default_rng(seed)
        sub = rng.choice(xs.shape[0], size=min(self.config.hyper_rows, xs.shape[0]),
                         replace=False)
        kernel = ConstantKernel(1.0, (1e-2, 1e2)) * RBF(np.ones(xs.shape[1]), (1e-2, 1e3)) + \
            WhiteKernel(0.1, (1e-4, 1e1))
        gpr = GaussianProcessRegressor(kernel, normalize_y=False, random_state=int(seed),
                                       n_restarts_optimizer=0)
        with warnings.catch_warnings():
            # Irrelevant inputs drive their length scale to the bound: expected, not a problem.
            warnings.simplefilter("ignore", ConvergenceWarning)
            gpr.fit(xs[sub], ys[sub])
        k = gpr.kernel_
        self.signal_var = float(k.k1.k1.constant_value)
        self.length_scale = np.atleast_1d(np.asarray(k.k1.k2.length_scale, dtype=np.float64))
        self.noise_var = float(k.k2.noise_level)
        self._set_training(xs / self.length_scale, ys)
        self.info = {"signal_var": self.signal_var, "noise_var": self.noise_var,
                     "length_scale": self.length_scale.tolist(), "rows": int(xs.shape[0])}

    def adapt(self, episodes: Sequence[Episode]) -> dict:
        """Add the rows of ``episodes`` to the neighbour set (hyper-parameters and scalers kept).

        A local GP's prediction is the nearby training rows', so new labelled rows adapt it
        where they are close to the query without a refit of the kernel.

        Returns:
            ``{"rows_added", "rows"}``.
        """
        windows = episode_windows(episodes, self.window)
        glance = episode_glances(episodes) if self.feature_set.glance else None
        x = self._x_scaler.transform(self._inputs(windows, glance)) / self.length_scale
        y = self._y_scaler.transform(self.coder.encode(
            self._targets(episode_poses(episodes), glance)))
        self._set_training(np.concatenate([self._train_x, x]),
                           np.concatenate([self._train_y, y]))
        return {"rows_added": int(x.shape[0]), "rows": int(self._train_x.shape[0])}

    def _set_training(self, train_x: np.ndarray, train_y: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self._train_x = np.ascontiguousarray(train_x)
        self._train_y = np.ascontiguousarray(train_y)
        self._tree = cKDTree(self._train_x)

    def predict_windows(self, windows: np.ndarray, glance: np.ndarray | None = None,
                        start: np.ndarray | None = None) -> np.ndarray:
        """(N, w, 6) [+ (N, 3)] → (N, 3) ``[x_mm, y_mm, θ_rad]`` (``start`` unused)."""
        pose, _ = self.predict_windows_var(windows, glance)
        return pose

    def predict_windows_var(self, windows: np.ndarray, glance: np.ndarray | None = None
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Poses (N, 3) and the GP's latent variance (N,) in standardised target units."""
        windows, glance = self.check_inputs(windows, glance)
        q = self._x_scaler.transform(self._inputs(windows, glance)) / self.length_scale
        mean, var = local_gp_predict(q, self._train_x, self._train_y, self._tree,
                                     self.signal_var, self.noise_var, self.config.neighbours,
                                     self.config.chunk)
        pose = self.coder.decode(self._y_scaler.inverse(mean))
        if glance is not None:
            pose = pose + glance
            pose[:, 2] = wrap_angle(pose[:, 2])
        return pose, var

    def _state(self) -> tuple[dict, dict[str, np.ndarray]]:
        arrays = {"train_x": self._train_x, "train_y": self._train_y,
                  "length_scale": self.length_scale,
                  "x_mean": self._x_scaler.mean, "x_scale": self._x_scaler.scale,
                  "y_mean": self._y_scaler.mean, "y_scale": self._y_scaler.scale}
        arrays |= {f"coder.{k}": v for k, v in self.coder.to_arrays().items()}
        config = {"gp": asdict(self.config), "signal_var": self.signal_var,
                  "noise_var": self.noise_var}
        return config, arrays

    @classmethod
    def _from_state(cls, fs: FeatureSet, window: int, config: dict,
                    arrays: dict[str, np.ndarray]) -> LocalGPObservationModel:
        model = cls(fs, window, LocalGPConfig(**config["gp"]))
        model.signal_var = float(config["signal_var"])
        model.noise_var = float(config["noise_var"])
        model.length_scale = np.asarray(arrays["length_scale"], np.float64)
        model._x_scaler = Standardizer(arrays["x_mean"], arrays["x_scale"])
        model._y_scaler = Standardizer(arrays["y_mean"], arrays["y_scale"])
        model.coder = PoseCoder.from_arrays(arrays, "coder.")
        model._set_training(np.asarray(arrays["train_x"], np.float64),
                            np.asarray(arrays["train_y"], np.float64))
        model.info = config.get("info", {})
        return model
