"""Declared contracts: the online cores' ABC, Filter.step's signature, the model-set protocols."""

from __future__ import annotations

import inspect

import pytest

from hapticpose.estimation.base import Filter, ObservationModel, OnlineCore
from hapticpose.estimation.contracts import ControlModels, EstimationModels
from hapticpose.estimation.models import ModelSet


def test_every_online_core_is_an_online_core_and_every_filter_takes_time():
    from hapticpose.control.estimator_process import EstimatorProcess
    from hapticpose.estimation.filters import ParticleFilter, ParticleFilterCore, UKFCore
    from hapticpose.estimation.observation_only import ObservationOnly
    from hapticpose.estimation.online import FusedFilter
    from hapticpose.estimation.smoothers import FixedLagCore, FixedLagSmoother

    for core in (ParticleFilterCore, UKFCore, FixedLagCore):
        assert issubclass(core, OnlineCore)
    assert FixedLagSmoother.core_class is FixedLagCore
    for cls in (Filter, FusedFilter, ParticleFilter, ObservationOnly, EstimatorProcess):
        params = list(inspect.signature(cls.step).parameters)
        assert params[:4] == ["self", "features", "action", "time_s"], cls
    with pytest.raises(TypeError):
        OnlineCore()  # abstract


def test_observation_models_declare_needs_start():
    from hapticpose.data import feature_set
    from hapticpose.estimation.observation import BACKENDS

    assert ObservationModel.needs_start.fget(None) is False
    for name, backend in BACKENDS.items():
        model = backend(feature_set(7), 5)
        assert model.needs_start is False, name
        assert "start" in inspect.signature(model.predict_windows).parameters, name


@pytest.mark.parametrize("protocol", [EstimationModels, ControlModels])
def test_model_set_provides_what_the_protocols_ask_for(protocol):
    init = set(inspect.signature(ModelSet.__init__).parameters)
    for name in protocol.__annotations__:
        assert name in init or hasattr(ModelSet, name), name
    for name, member in vars(protocol).items():
        if inspect.isfunction(member) and not name.startswith("_"):
            assert list(inspect.signature(getattr(ModelSet, name)).parameters) == \
                list(inspect.signature(member).parameters), name


def test_moved_names_are_the_same_objects_at_their_old_paths():
    from hapticpose.control import feature_buffer, linearize, modelset_rollout
    from hapticpose.control import rollout as old
    from hapticpose.estimation import inference
    from hapticpose.estimation.inference import dense_forms
    from hapticpose.estimation.observation import fitting
    from hapticpose.estimation.observation import nets as old_nets

    assert old.FeatureBuffer is feature_buffer.FeatureBuffer
    assert old.DenseDeltaEnsemble is dense_forms.DenseDeltaEnsemble
    assert old.linearize_observe is linearize.linearize_observe
    assert old.ModelSetRolloutModel is modelset_rollout.ModelSetRolloutModel
    assert old_nets.FitConfig is fitting.FitConfig
    assert old_nets.run_batched is inference.run_batched
    with pytest.raises(AttributeError):
        old.nope  # noqa: B018
