"""The on-disk format of components and model sets, version 3, defined once (pydantic).

Every JSON file a model set holds is validated against these models at load: unknown keys,
missing keys, wrong types and out-of-range values are refused with one line naming the file and
the key (`validate`). A change to any of them is a new format version and a converter in
`hapticpose.estimation.upgrade` (the only place older sets are read), never a silent default.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hapticpose.errors import printable

#: The current format version of model sets and their components.
FORMAT_VERSION = 3
MODELSET_FORMAT = "hapticpose-modelset"
COMPONENT_FORMAT = "hapticpose-component"

PosInt = Annotated[int, Field(ge=1)]
NonNegInt = Annotated[int, Field(ge=0)]
PosFinite = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFinite = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]
Column = Annotated[int, Field(ge=0, le=5)]
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
#: A file inside the set: relative, forward slashes, no ``..``, no hidden parts.
_SEGMENT = r"[A-Za-z0-9_][A-Za-z0-9_.\-]*"
RelPath = Annotated[str, Field(pattern=rf"^{_SEGMENT}(/{_SEGMENT})*$", max_length=200)]


class _Strict(BaseModel):
    """No unknown keys, no type coercion (``"5"`` is not 5, ``true`` is not 1)."""

    model_config = ConfigDict(extra="forbid", strict=True)


# --- components -------------------------------------------------------------------------------

class FeatureSetEntry(_Strict):
    """A feature combination as saved (checked against this hapticpose's table at load)."""

    number: Annotated[int, Field(ge=1, le=9)]
    name: str
    columns: list[Column]
    glance: bool


class WeightsEntry(_Strict):
    """The component's safetensors file and its sha256."""

    file: Literal["weights.safetensors"]
    sha256: Sha256


class NetSchema(_Strict):
    """`NetConfig` of a window network."""

    kind: Literal["mlp", "lstm"]
    hidden: list[PosInt]
    lstm_hidden: PosInt
    lstm_layers: PosInt
    dropout: Probability


class FitSchema(_Strict):
    """`FitConfig` (optimisation settings; they do not change predictions, kept for the record)."""

    epochs: NonNegInt
    batch_size: PosInt
    lr: PosFinite
    weight_decay: NonNegFinite
    patience: NonNegInt
    max_train_rows: NonNegInt


class NeuralObservationConfig(_Strict):
    """Γ as an MLP/LSTM ensemble: ``start_relative`` is explicit (empty: raw inputs)."""

    net: NetSchema
    fit: FitSchema
    members: PosInt
    start_relative: list[Column]
    info: dict[str, Any]


class LocalGPParams(_Strict):
    """`LocalGPConfig`."""

    neighbours: PosInt
    rows: PosInt
    hyper_rows: PosInt
    chunk: PosInt
    glance_input: bool


class StreamObservationConfig(_Strict):
    """The stream Γ (an LSTM over whole episodes, `observation.stream`)."""

    hidden: PosInt
    head: PosInt
    dropout: Probability
    fit: FitSchema
    start_relative: list[Column]
    info: dict[str, Any]


class GPObservationConfig(_Strict):
    """Γ as a local GP."""

    gp: LocalGPParams
    signal_var: PosFinite
    noise_var: PosFinite
    info: dict[str, Any]


class CriticConfig(_Strict):
    """The NLL critic."""

    net: NetSchema
    fit: FitSchema
    info: dict[str, Any]


class EnsembleSchema(_Strict):
    """`TransitionConfig`."""

    members: PosInt
    hidden: list[PosInt]
    dropout: Probability
    lstm_hidden: PosInt


class NetTransitionConfig(_Strict):
    """MLP/LSTM transition ensemble."""

    history: NonNegInt
    ensemble: EnsembleSchema
    fit: FitSchema
    info: dict[str, Any]


class GPTransitionParams(_Strict):
    """`GPTransitionConfig`."""

    support_rows: PosInt
    hyper_rows: PosInt
    max_iter: PosInt
    chunk: PosInt


class GPTransitionSchema(_Strict):
    """GP transition."""

    history: NonNegInt
    gp: GPTransitionParams
    signal_var: PosFinite
    noise_var: PosFinite
    info: dict[str, Any]


class OdometryConfig(_Strict):
    """The haptic-odometry motion prior."""

    form: Literal["odometry"]
    history: NonNegInt
    hidden: list[PosInt]
    fit: FitSchema
    info: dict[str, Any]


#: (role, backend) → the schema of the component's ``config``.
CONFIG_SCHEMAS: dict[tuple[str, str], type[_Strict]] = {
    ("observation", "mlp"): NeuralObservationConfig,
    ("observation", "lstm"): NeuralObservationConfig,
    ("observation", "gp"): GPObservationConfig,
    ("observation", "stream-lstm"): StreamObservationConfig,
    ("critic", "nll"): CriticConfig,
    ("transition", "mlp"): NetTransitionConfig,
    ("transition", "lstm"): NetTransitionConfig,
    ("transition", "gp"): GPTransitionSchema,
    ("motion", "odometry"): OdometryConfig,
}


class ComponentManifest(_Strict):
    """``component.json``: one learned component.

    ``layout`` says how ensemble weights are stored: ``batched`` (version 3: one module under
    ``net.``, every parameter with the member axis first, linear weights (E, in, out), biases
    (E, 1, out), the standardisation as the input layer's ``net.input.*`` buffers); version 2's
    ``members`` (one state dict per member) is read by `ComponentManifestV2` and converted.
    """

    format: Literal["hapticpose-component"]
    version: Literal[3]
    role: Literal["observation", "critic", "transition", "motion"]
    backend: str
    layout: Literal["batched"]
    window: PosInt
    feature_set: FeatureSetEntry | None
    config: dict[str, Any]
    weights: WeightsEntry

    @model_validator(mode="after")
    def _known_backend(self) -> ComponentManifest:
        if (self.role, self.backend) not in CONFIG_SCHEMAS:
            known = sorted(b for r, b in CONFIG_SCHEMAS if r == self.role)
            raise ValueError(f"unknown {self.role} backend {self.backend!r} (known: "
                             f"{', '.join(known)})")
        if (self.feature_set is None) != (self.role == "transition"):
            raise ValueError("feature_set must be given for every role but transition")
        return self


# --- model sets -------------------------------------------------------------------------------

class ComponentRef(_Strict):
    """Where a component lives in the set and which backend wrote it."""

    dir: Literal["observation", "critic", "transition", "motion", "stream_observation"]
    backend: str


class Components(_Strict):
    """The set's components.

    ``motion`` only for the odometry motion prior (it has weights); ``stream_observation`` only
    where `hapticpose train --stream-gamma` fitted the stream Γ.
    """

    observation: ComponentRef
    critic: ComponentRef
    transition: ComponentRef
    motion: ComponentRef | None
    stream_observation: ComponentRef | None = None


class MotionPriorEntry(_Strict):
    """The kept motion prior: its form, σ calibration (3,) and, for Γ-difference, base var (3,)."""

    form: Literal["odometry", "gamma-difference"]
    calibration: Annotated[list[PosFinite], Field(min_length=3, max_length=3)]
    base_var: Annotated[list[PosFinite], Field(min_length=3, max_length=3)] | None

    @model_validator(mode="after")
    def _base_var_iff_gamma(self) -> MotionPriorEntry:
        if (self.base_var is None) != (self.form == "odometry"):
            raise ValueError("base_var is given for the gamma-difference form and only for it")
        return self


class Provenance(_Strict):
    """What made the set: versions, git commit, CPU, time (None where unknown, e.g. upgraded)."""

    hapticpose_version: str
    git_commit: str | None
    python_version: str | None
    torch_version: str | None
    numpy_version: str | None
    gtsam_version: str | None
    cpu: str | None
    platform: str | None
    created_utc: str | None


class UpgradeStep(_Strict):
    """One conversion `hapticpose models upgrade` made."""

    from_version: PosInt
    to_version: PosInt
    hapticpose_version: str
    utc: str
    #: files of the older set left out, with why (absent when none was)
    dropped: dict[str, str] | None = None


class BaseSet(_Strict):
    """The set this one was derived from (adapted / re-calibrated sets): its ``sha256``."""

    sha256: Sha256
    path: str | None


class ModelSetManifest(_Strict):
    """``manifest.json`` of a model set, version 3.

    ``files`` holds the sha256 of every other file of the set (any file added, removed or
    changed is refused at load); ``sha256`` is the hash of this manifest's canonical JSON without
    that key, so the manifest is covered too and names the whole set (`BaseSet`).
    """

    format: Literal["hapticpose-modelset"]
    version: Literal[3]
    feature_set: FeatureSetEntry
    window: PosInt
    history: NonNegInt
    components: Components
    motion_prior: MotionPriorEntry
    calibration: Literal["calibration.json"] | None
    envelope: Literal["envelope.json"] | None
    files: dict[RelPath, Sha256]
    provenance: Provenance
    upgraded: list[UpgradeStep]
    base: BaseSet | None
    data: dict[str, Any]
    training: dict[str, Any]
    sha256: Sha256

    @model_validator(mode="after")
    def _motion_component(self) -> ModelSetManifest:
        if (self.components.motion is None) != (self.motion_prior.form != "odometry"):
            raise ValueError("components.motion is given for the odometry motion prior and only "
                             "for it")
        return self


class ComponentManifestV2(ComponentManifest):
    """A version-2 ``component.json`` (ensemble weights one state dict per member)."""

    version: Literal[2]
    layout: Literal["members"]


class ModelSetManifestV2(ModelSetManifest):
    """A version-2 ``manifest.json`` (its components are `ComponentManifestV2`)."""

    version: Literal[2]


def validate(schema: type[BaseModel], data: Any, where: str) -> Any:
    """``schema.model_validate(data)``, a failure as one `ValueError` line naming file and key.

    Args:
        schema: the pydantic model.
        data: the parsed JSON.
        where: the file, for the message.

    Raises:
        ValueError: ``"{where}: key 'a.b': <what is wrong>"`` (the first problem; ``+N more``).
    """
    try:
        return schema.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        first = errors[0]
        key = ".".join(printable(p) for p in first["loc"]) or "(top level)"
        more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ValueError(f"{where}: key '{key}': {first['msg']}{more}") from None


def non_finite_path(value: Any, path: str = "", allow_inf: bool = False) -> str | None:
    """The key path of the first NaN (or, unless ``allow_inf``, ±inf) inside parsed JSON."""
    if isinstance(value, float) and (math.isnan(value) or
                                     (not allow_inf and not math.isfinite(value))):
        return path or "(top level)"
    items = value.items() if isinstance(value, dict) else \
        enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        found = non_finite_path(v, f"{path}.{k}" if path else str(k), allow_inf)
        if found:
            return found
    return None
