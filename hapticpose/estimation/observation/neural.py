"""`NeuralObservationModel`: Γ as a torch network over a raw window (the MLP and LSTM backends)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.batched import init_members
from hapticpose.estimation.learned.fitting import (
    FitConfig,
    fine_tune_episodes,
    fit_network,
    seed_torch,
    to_tensor,
)
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.base import WindowObservationModel
from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble
from hapticpose.estimation.observation.windows import (
    PoseCoder,
    episode_glances,
    episode_poses,
    episode_starts,
    episode_windows,
    relative_to_start,
)

#: Feature columns of the ``start_relative`` option as `hapticpose train --relative-angles` sets
#: it: the actuator angles q1, q2.
ANGLE_COLUMNS = (0, 1)


def encode_glance(glance: np.ndarray) -> np.ndarray:
    """(N, 3) glance pose → (N, 4) network input [x, y, cos θ, sin θ] (θ may cross ±π)."""
    return np.column_stack([glance[:, :2], np.cos(glance[:, 2]), np.sin(glance[:, 2])])


def torch_encode_glance(glance: torch.Tensor) -> torch.Tensor:
    """Torch form of `encode_glance`."""
    return torch.cat([glance[:, :2], torch.cos(glance[:, 2:3]), torch.sin(glance[:, 2:3])], -1)


class _NeedsStart(nn.Module):
    """Γ's ensemble behind a guard, for start-relative models.

    Code that runs ``model.net`` directly passes raw windows without the episode's first row;
    for a start-relative Γ that would give wrong poses silently, so the guard raises instead.
    The ensemble itself is ``self.ensemble`` (saved under the same names as an unguarded one).
    """

    def __init__(self, ensemble: WindowEnsemble):
        super().__init__()
        self.ensemble = ensemble

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """Refuses: use ``predict_windows`` / ``torch_predict`` with ``start``."""
        raise ModelInputError("this Γ takes the actuator angles relative to the episode's first "
                              "row: call predict_windows / torch_predict with start=(N, 6), "
                              "not its network directly")


#: Smallest resultant length read from Γ's (cos θ, sin θ): its variance −2 ln ρ is then 27.6
#: rad², beyond every angle's 95 % interval already (a finite bound, not a zero's infinity).
THETA_RESULTANT_FLOOR = 1e-6


class NeuralObservationModel(WindowObservationModel):
    """Γ as a `WindowEnsemble` (members averaged); the output is [x̃, ỹ, cos θ, sin θ].

    With a glance set the network predicts the pose RELATIVE to the glance (s_t − s_0, θ wrapped)
    from the window and the glance, so it cannot simply memorise absolute poses of training
    episodes from the glance.

    With ``start_relative`` columns (e.g. the actuator angles, `ANGLE_COLUMNS`) those inputs are
    taken relative to the episode's first feature row, ``x − x_0 + base`` (``base`` the training
    mean of x_0): the actuator-angle baseline drifts between recording sessions (a calibration
    step, see the dataset README). Prediction then needs ``start``, the episode's first row.
    """

    backend = "neural"
    has_theta_spread = True
    default_net = NetConfig()
    default_fit = FitConfig()
    default_members = 1

    def __init__(self, feature_set: FeatureSet, window: int = 5, net: NetConfig | None = None,
                 fit: FitConfig | None = None, members: int | None = None,
                 start_relative: Sequence[int] = ()):
        super().__init__(feature_set, window)
        self.members = int(members or self.default_members)
        if self.members < 1:
            raise ValueError(f"members must be ≥ 1, got {self.members}")
        self.start_relative = tuple(int(c) for c in start_relative)
        if any(c < 0 or c > 5 for c in self.start_relative) or \
                len(set(self.start_relative)) != len(self.start_relative):
            raise ValueError(f"start_relative must be distinct feature columns 0..5, got "
                             f"{self.start_relative}")
        #: (len(start_relative),) training mean of the episodes' first rows in those columns.
        self.start_base: np.ndarray | None = None
        self.net_config = net or dataclasses.replace(self.default_net)
        self.fit_config = fit or dataclasses.replace(self.default_fit)
        self.net: WindowEnsemble | _NeedsStart | None = None
        self.coder: PoseCoder | None = None

    @property
    def needs_start(self) -> bool:
        """Whether prediction needs the episode's first feature row (``start``)."""
        return bool(self.start_relative)

    def _ensemble(self) -> WindowEnsemble:
        return self.net.ensemble if isinstance(self.net, _NeedsStart) else self.net

    def _fast(self):  # noqa: ANN202
        """The ensemble's derived inference form (`hapticpose.estimation.inference`)."""
        from hapticpose.estimation.inference import to_inference

        return to_inference(self._ensemble())

    def _set_net(self, ensemble: WindowEnsemble) -> None:
        self.net = _NeedsStart(ensemble).eval() if self.needs_start else ensemble.eval()

    def _relative(self, windows, start):  # noqa: ANN001, ANN202 - numpy or torch
        """Windows with the start-relative columns shifted (unchanged when there are none)."""
        if not self.needs_start:
            return windows
        if start is None:
            raise ModelInputError(
                "this Γ was trained with the actuator angles relative to the episode's first row "
                "(--relative-angles): pass start, the episode's first (6,) feature row per window")
        if isinstance(start, np.ndarray) or not hasattr(start, "clone"):
            start = check_array("start", start, (windows.shape[0], 6))
        elif tuple(start.shape) != (windows.shape[0], 6):
            raise ModelInputError(f"start must have shape ({windows.shape[0]}, 6), got "
                                  f"{tuple(start.shape)}")
        return relative_to_start(windows, start, self.start_relative, self.start_base)

    def _build(self, windows: np.ndarray, target_pose: np.ndarray, glance: np.ndarray | None
               ) -> None:
        cols = list(self.feature_set.columns)
        rows = windows[:, -1, :][:, cols]
        scaler = Standardizer.fit(rows)
        self.coder = PoseCoder.fit(target_pose)
        extra = None
        if glance is not None:
            # floor 0.1 (mm, or unit cos/sin): where the glance does not vary in training (the
            # cylinders' θ is 0 at row 0) a 1e-6 floor turned another object's glance θ into
            # inputs of ~1e5 and transferred predictions of ~1e6 mm
            extra = Standardizer.fit(encode_glance(glance), floor=0.1)
        self._stats = (cols, scaler, extra)

    def _network(self, seed: int) -> WindowEnsemble:
        """The untrained ensemble.

        Member i is initialised from seed ``seed`` (i = 0) or ``seed·1000 + i`` (each member as
        the per-member code seeded it).
        """
        cols, scaler, extra = self._stats
        net = WindowEnsemble(self.net_config, self.members, cols, self.window, scaler.mean,
                             scaler.scale, 4, None if extra is None else extra.mean,
                             None if extra is None else extra.scale)
        init_members(net, [seed] + [seed * 1000 + i for i in range(1, self.members)])
        return net

    def _loss(self):  # noqa: ANN202
        w = torch.tensor([1.0, 1.0, 0.5 / self.coder.theta_scale ** 2,
                          0.5 / self.coder.theta_scale ** 2])

        def loss(net, batch):  # noqa: ANN001, ANN202
            x, y, g = batch if len(batch) == 3 else (*batch, None)
            return (((net(x, g) - y) ** 2) * w).sum(-1).mean(-1)      # (E,) member losses

        return loss

    def _fit(self, episodes: list[Episode], validation: list[Episode], seed: int,
             progress: bool) -> None:
        windows = episode_windows(episodes, self.window)
        if self.needs_start:
            self.start_base = np.mean([ep.features[0, list(self.start_relative)]
                                       for ep in episodes], axis=0)
            windows = self._relative(windows, episode_starts(episodes))
        pose = episode_poses(episodes)
        glance = episode_glances(episodes) if self.feature_set.glance else None
        target = self._targets(pose, glance)
        self._build(windows, target, glance)
        train = [to_tensor(windows), to_tensor(self.coder.encode(target))]
        if glance is not None:
            train.append(to_tensor(encode_glance(glance)))
        val = self.training_tensors(validation) if validation else None
        net = self._network(seed)
        hist = fit_network(net, self._loss(), tuple(train), None if val is None else tuple(val),
                           self.fit_config, seed, progress=progress,
                           label=f"observation {self.backend} ×{self.members}")
        self._set_net(net)
        self.info = {"members": self.members, "epochs": hist["epochs"],
                     "best_epoch": hist["best_epoch"], "best_val_loss": hist["best_val_loss"]}

    def training_tensors(self, episodes: Sequence[Episode]) -> list[torch.Tensor]:
        """Network inputs and targets of labelled episodes with this model's fitted scalers.

        Returns:
            ``[windows (N, w, 6), encoded target (N, 4)]`` (+ ``encoded glance (N, 4)`` for a
            glance set), windows already taken relative to each episode's start when needed.
        """
        windows = episode_windows(episodes, self.window)
        if self.needs_start:
            windows = self._relative(windows, episode_starts(episodes))
        glance = episode_glances(episodes) if self.feature_set.glance else None
        out = [to_tensor(windows),
               to_tensor(self.coder.encode(self._targets(episode_poses(episodes), glance)))]
        if glance is not None:
            out.append(to_tensor(encode_glance(glance)))
        return out

    def adapt(self, episodes: Sequence[Episode], validation: Sequence[Episode], *,
              strengths: Sequence[float], fit: FitConfig, seed: int,
              folds: Sequence[tuple[Sequence[Episode], Sequence[Episode]]] = ()) -> dict:
        """Fine-tune the members on ``episodes``, each pulled toward its current weights.

        The scalers, the pose coder and ``start_base`` stay the base's; the pull strength of
        each member is chosen on ``validation`` (`fine_tune_network`).
        ``folds`` (``(fitted, validation)`` episode pairs): choose the pull strength and the
        epoch count by cross-validation over them instead (`fine_tune_network_folds`, through
        `fine_tune_episodes`).

        Returns:
            one `fine_tune_network` record per member.
        """
        seed_torch(seed)
        records = fine_tune_episodes(self._ensemble(), self._loss(),
                                     lambda eps: tuple(self.training_tensors(eps)), episodes,
                                     validation, folds, fit, seed, strengths)
        return {"members": records}

    # --- prediction ---------------------------------------------------------------------------
    def _episode_inputs(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """``start``: the episode's first row for every window, when Γ is start-relative."""
        if not self.needs_start:
            return {}
        return {"start": np.repeat(features[:1], features.shape[0], axis=0)}

    def predict_windows(self, windows: np.ndarray, glance: np.ndarray | None = None,
                        start: np.ndarray | None = None) -> np.ndarray:
        """(N, w, 6) [+ (N, 3) glance] [+ (N, 6) start] → (N, 3) ``[x_mm, y_mm, θ_rad]``.

        ``start`` (the first feature row of each window's episode) is required by start-relative
        models (`needs_start`) and ignored by the others.
        """
        windows, glance = self.check_inputs(windows, glance)
        return self._predict_shifted(self._relative(windows, start), glance)

    def predict_checked(self, windows: np.ndarray, glance: np.ndarray | None = None,
                        start: np.ndarray | None = None) -> np.ndarray:
        """`predict_windows` without `check_inputs` (the caller checked, ``start`` too): (N, 3)."""
        return self._predict_shifted(self._shifted_checked(windows, start), glance)

    def _shifted_checked(self, windows: np.ndarray, start: np.ndarray | None) -> np.ndarray:
        """Checked windows taken relative to a checked ``start`` (when the model needs it)."""
        if self.needs_start and start is not None:  # checked: shift without checking again
            return relative_to_start(windows, start, self.start_relative, self.start_base)
        return self._relative(windows, start)

    def _predict_shifted(self, windows: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
        """Poses (N, 3) of checked windows already taken relative to the start (when needed)."""
        return self._decoded(self._fast().run(windows, self._extra(glance)), glance)

    def _extra(self, glance: np.ndarray | None) -> np.ndarray | None:
        return None if glance is None else encode_glance(glance)

    def _decoded(self, out: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
        pose = self.coder.decode(out)
        if glance is not None:
            pose = pose + glance
            pose[:, 2] = wrap_angle(pose[:, 2])
        return pose

    def predict_with_theta_spread(self, windows: np.ndarray, glance: np.ndarray | None = None,
                                  start: np.ndarray | None = None
                                  ) -> tuple[np.ndarray, np.ndarray]:
        """`predict_checked`'s poses and the θ variance of Γ's own output, −2 ln ρ [rad²].

        Γ regresses (cos θ, sin θ) (averaged over its members), so its output estimates the
        mean of e^{iθ} given the window: its length ρ is the mean resultant length of θ there,
        and −2 ln ρ the variance of the wrapped normal with that length. Where Γ cannot tell θ
        (its members disagree, or the training windows like this one had θ all around) ρ falls
        toward 0 and the variance grows, whatever the critic says. ρ ≥ 1 gives 0.
        """
        out = self._fast().run(self._shifted_checked(windows, start), self._extra(glance))
        resultant = np.clip(np.hypot(out[:, 2], out[:, 3]), THETA_RESULTANT_FLOOR, 1.0)
        return self._decoded(out, glance), -2.0 * np.log(resultant)

    @property
    def has_member_spread(self) -> bool:
        """An ensemble of two or more members can say how far they disagree."""
        return self.members > 1

    def member_position_spread(self, windows: np.ndarray, glance: np.ndarray | None = None,
                               start: np.ndarray | None = None) -> np.ndarray:
        """(N,) σ_x + σ_y of the members' positions for checked windows [mm].

        The members were trained from different initial weights on the same episodes: where
        they part, the window is unlike those they were fitted on (an epistemic spread, which
        the critic, fitted to Γ's error on the critic role, does not see). The glance shifts
        every member's pose alike, so it enters only as the networks' input.
        """
        if not self.has_member_spread:
            return super().member_position_spread(windows, glance, start)
        return self.predict_with_member_spread(windows, glance, start)[2]

    def predict_with_member_spread(self, windows: np.ndarray, glance: np.ndarray | None = None,
                                   start: np.ndarray | None = None
                                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses, θ variances and spread from one pass of the members: (N, 3), (N,), (N,).

        The poses and θ variances of `predict_with_theta_spread` and the spread of
        `member_position_spread`.

        The poses are the members' mean output decoded, as `predict_checked` gives them (to
        float32 rounding: the mean is taken after the members' last layer, not folded into it).
        """
        out = self._fast().member_outputs(self._shifted_checked(windows, start),
                                          self._extra(glance))
        mean = out.mean(axis=0)
        resultant = np.clip(np.hypot(mean[:, 2], mean[:, 3]), THETA_RESULTANT_FLOOR, 1.0)
        spread = (out[:, :, :2].std(axis=0) * self.coder.xy_scale).sum(axis=1)
        return self._decoded(mean, glance), -2.0 * np.log(resultant), spread

    def torch_predict(self, windows: torch.Tensor, glance: torch.Tensor | None = None,
                      start: torch.Tensor | None = None, bf16: bool = False) -> torch.Tensor:
        """(B, w, 6) [+ (B, 3)] [+ (B, 6) start] torch → (B, 3) torch, no grad; as numpy.

        ``bf16``: the network pass under bfloat16 autocast (the MPC rollouts); the decoding to
        millimetres stays float32 (a bf16 pose would be quantised to 1 mm at y ≈ 130 mm).
        """
        with torch.no_grad():
            extra = None if glance is None else torch_encode_glance(glance.float())
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = self._fast()(self._relative(windows.float(), start), extra)
            pose = self.coder.decode_torch(out, glance)
        return pose.to(windows.dtype)

    # --- persistence --------------------------------------------------------------------------
    def _state(self) -> tuple[dict, dict[str, np.ndarray]]:
        arrays = {f"net.{k}": v.detach().cpu().numpy()
                  for k, v in self._ensemble().state_dict().items()}
        arrays |= {f"coder.{k}": v for k, v in self.coder.to_arrays().items()}
        config = {"net": self.net_config.to_json(), "fit": dataclasses.asdict(self.fit_config),
                  "members": self.members, "start_relative": list(self.start_relative)}
        if self.needs_start:
            arrays["start_base"] = np.asarray(self.start_base, dtype=np.float64)
        return config, arrays

    @classmethod
    def _from_state(cls, fs: FeatureSet, window: int, config: dict,
                    arrays: dict[str, np.ndarray]) -> NeuralObservationModel:
        members = int(config["members"])
        model = cls(fs, window, NetConfig.from_json(config["net"]), FitConfig(**config["fit"]),
                    members=members, start_relative=config["start_relative"])
        if model.needs_start:
            model.start_base = np.asarray(arrays["start_base"], np.float64)
            if model.start_base.shape != (len(model.start_relative),):
                raise ValueError(f"start_base has shape {model.start_base.shape}")
        elif "start_base" in arrays:
            raise ValueError("a start_base array but no start_relative columns")
        model.coder = PoseCoder.from_arrays(arrays, "coder.")
        extra_mean = arrays.get("net.extra.mean")
        has_extra = extra_mean is not None and extra_mean.size > 0
        ensemble = WindowEnsemble(model.net_config, members, fs.columns, window,
                                  arrays["net.input.mean"], arrays["net.input.scale"], 4,
                                  extra_mean if has_extra else None,
                                  arrays["net.extra.scale"] if has_extra else None)
        state = {k[4:]: torch.as_tensor(v) for k, v in arrays.items() if k.startswith("net.")}
        ensemble.load_state_dict(state)
        model._set_net(ensemble)
        model.info = config.get("info", {})
        return model
