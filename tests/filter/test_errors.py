"""Every bad argument ends in a typed error that names it (pcbf_filter.errors)."""

from __future__ import annotations

import numpy as np
import pytest

from pcbf_filter import (
    CBFQP,
    FilterConfig,
    InvalidArgumentError,
    InvalidTypeError,
    NonFiniteError,
    SafetyFilter,
    SafetyState,
    constraints_from_state,
    constraints_from_states,
    pairwise_constraints,
)
from pcbf_filter.noise import NoiseModel, OnlineNoiseEstimator
from pcbf_filter.validation import check_covariance

PRIOR = NoiseModel(mean=[0.0, 0.0], cov=np.eye(2))


def _state(k=1, **changes):
    fields = dict(
        p_ego=[0.0, 0.0],
        v_ego=[10.0, 0.0],
        p_others=[[20.0 + 10.0 * i, 0.0] for i in range(k)],
        v_others=[[2.0, 0.0]] * k,
        action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, 0.0],
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.1,
    )
    fields.update(changes)
    return SafetyState(**fields)


def _filter():
    return SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0))


# Calls whose error was a bare ValueError/TypeError/AttributeError from a
# conversion, or named the QP's argument instead of the caller's.
UNNAMED_BEFORE = [
    ("slack_weight", lambda: CBFQP(1, -1, 1, slack_weight="x")),
    ("n_vehicles", lambda: OnlineNoiseEstimator(PRIOR, n_vehicles="x")),
    ("window", lambda: OnlineNoiseEstimator(PRIOR, window="x")),
    ("forgetting", lambda: OnlineNoiseEstimator(PRIOR, forgetting="x")),
    ("min_samples", lambda: OnlineNoiseEstimator(PRIOR, min_samples=None)),
    ("n_samples", lambda: NoiseModel(mean=[0, 0], cov=np.eye(2), n_samples="x")),
    ("sigma", lambda: NoiseModel.isotropic("x")),
    ("keys", lambda: OnlineNoiseEstimator(PRIOR).update([[0, 0]], [[0, 0]], 0.1, 5)),
    ("states", lambda: constraints_from_states([1], FilterConfig())),
    ("action", lambda: _filter().filter(_state(), ["x"])),
    ("action", lambda: _filter().filter(_state(), [1.0, 2.0])),
    ("action", lambda: _filter().filter(_state(), [np.nan])),
    ("action", lambda: _filter().filter(_state(), [1e200])),
    ("actions", lambda: _filter().filter_batch([_state()], [[1e200]])),
]


@pytest.mark.parametrize(("argument", "call"), UNNAMED_BEFORE)
def test_error_names_its_argument(argument, call):
    with pytest.raises(InvalidArgumentError) as info:
        call()
    assert info.value.argument == argument
    assert str(info.value).startswith(f"{argument}: ")


def test_renamed_errors_keep_their_type():
    with pytest.raises(NonFiniteError):
        _filter().filter(_state(), [np.inf])


@pytest.mark.parametrize("k", [1, 8, 9, 12])
def test_huge_covariances_get_one_verdict_on_both_paths(k):
    """Entries beyond ~1e154: <= 8 blocks raised a bare OverflowError, more
    blocks accepted even a non-PSD matrix (its determinant was inf - inf)."""
    psd = np.broadcast_to([[1e155, 0.0], [0.0, 1e155]], (k, 2, 2))
    not_psd = np.broadcast_to([[1e155, 2e155], [2e155, 1e155]], (k, 2, 2))
    check_covariance("cov_others", psd)
    _state(k, cov_others=psd)
    with pytest.raises(InvalidArgumentError) as info:
        check_covariance("cov_others", not_psd)
    assert info.value.argument == "cov_others"
    with pytest.raises(InvalidArgumentError) as info:
        _state(k, cov_others=not_psd)
    assert info.value.argument == "cov_others"
    with pytest.raises(InvalidArgumentError, match="symmetric"):
        check_covariance("cov", np.broadcast_to([[1.7e308, -1.7e308]] * 2, (k, 2, 2)))


@pytest.mark.parametrize("k", [1, 12])  # plain-float and vectorised rows
@pytest.mark.parametrize(
    ("field", "changes"),
    [
        ("p_ego", {"p_ego": [1e200, 0.0]}),
        ("p_others", {"p_others": None}),  # filled in below
        ("cov_others", {"cov_others": None}),
    ],
)
def test_rows_that_overflow_name_the_input(k, field, changes):
    """Positions of 1e200 gave NaN rows silently."""
    if field == "p_others":
        changes = {"p_others": [[1e200, 0.0]] * k}
    elif field == "cov_others":
        changes = {"cov_others": np.broadcast_to(np.eye(2) * 1e307, (k, 2, 2))}
    state = _state(k, **changes)
    cfg = FilterConfig()
    for call in (
        lambda: constraints_from_state(state, cfg),
        lambda: constraints_from_states([state, state], cfg),
        lambda: _filter().filter(state, [0.0]),
    ):
        with pytest.raises(InvalidArgumentError) as info:
            call()
        assert info.value.argument == field
    with pytest.raises(InvalidArgumentError) as info:
        pairwise_constraints(
            state.p_ego,
            state.v_ego,
            state.p_others,
            state.v_others,
            cov_others=state.cov_others,
            r_safe=8.0,
            eta=0.99,
            alpha=0.75,
            dt=0.01,
        )
    assert info.value.argument == field


def test_unknown_config_keys_raise_one_type_that_is_type_and_value_error():
    from pcbf_filter import FilterConfig, UnknownKeyError
    from pcbf_filter.validation import check_config_keys

    assert issubclass(UnknownKeyError, TypeError)
    assert issubclass(UnknownKeyError, InvalidArgumentError)
    assert issubclass(UnknownKeyError, ValueError)
    for call in (
        lambda: FilterConfig.from_dict({"alpah": 1.0}),
        lambda: FilterConfig().replace(alpah=1.0),
        lambda: check_config_keys(FilterConfig, ["eta", "alpah"]),
    ):
        with pytest.raises(UnknownKeyError, match="alpah: unknown FilterConfig key"):
            call()
    check_config_keys(FilterConfig, ["eta", "extra"], extra=["extra"])


def test_unknown_key_error_survives_one_message_reraise_and_pickle():
    import pickle

    from pcbf_filter import UnknownKeyError

    err = UnknownKeyError("alpah", "unknown FilterConfig key")
    again = type(err)(f"{err} (raised from the env creator)")
    assert again.argument == "alpah" and str(again).startswith(str(err))
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is UnknownKeyError and str(back) == str(err)
    assert back.argument == "alpah"


def _rows(**kw):
    return pairwise_constraints(
        [0.0, 0.0], [1.0, 0.0], [[9.0, 0.0]], [[0.0, 0.0]],
        r_safe=8.0, eta=0.99, alpha=0.75, dt=0.01, **kw,
    )  # fmt: skip


# Arguments of the wrong type that were coerced silently (a bool for an int,
# a numeric string for a float) or raised an error that named nothing.
WRONG_TYPE = [
    ("strict", lambda: CBFQP(1, -1.0, 1.0, strict=1)),
    ("n_actions", lambda: CBFQP(True, -1.0, 1.0)),
    ("config", lambda: SafetyFilter(None, CBFQP(1, -1.0, 1.0))),
    ("qp", lambda: SafetyFilter(FilterConfig(), None)),
    ("order", lambda: FilterConfig(order=True)),
    ("speed_max", lambda: _state(speed_max="5")),
    ("footprint", lambda: _state(footprint=("4.5", "1.8"))),
    ("states", lambda: constraints_from_states([_state(), "x"], FilterConfig())),
    ("forgetting", lambda: OnlineNoiseEstimator(PRIOR, forgetting=True)),
    ("prior", lambda: OnlineNoiseEstimator(None)),  # type: ignore[arg-type]
    ("n_samples", lambda: NoiseModel(mean=[0, 0], cov=np.eye(2), n_samples=3.7)),
    ("action_map", lambda: _rows(action_map=np.eye(2))),
]


@pytest.mark.parametrize(("argument", "call"), WRONG_TYPE)
def test_wrong_types_raise_invalid_type_error_naming_the_argument(argument, call):
    with pytest.raises(InvalidTypeError) as info:
        call()
    assert info.value.argument == argument
    assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)
