"""SafetyState / FilterConfig validation and the one row-building function."""

from __future__ import annotations

import numpy as np
import pytest

from pcbf_filter import (
    FilterConfig,
    InvalidArgumentError,
    InvalidShapeError,
    InvalidTypeError,
    SafetyState,
    constraints_from_state,
    constraints_from_states,
    pairwise_constraints,
)


def make_state(k=2, seed=0, n_a=1):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(k, 2, 2)) * 0.3
    return SafetyState(
        p_ego=rng.normal(0, 10, 2),
        v_ego=rng.normal(0, 5, 2),
        p_others=rng.normal(0, 10, (k, 2)),
        v_others=rng.normal(0, 5, (k, 2)),
        action_matrix=rng.normal(size=(2, n_a)),
        action_offset=rng.normal(size=2),
        action_low=-np.ones(n_a),
        action_high=np.ones(n_a),
        dt=0.1,
        cov_others=L @ np.swapaxes(L, -1, -2),
        mean_others=rng.normal(0, 0.1, (k, 2)),
    )


def test_state_is_a_read_only_snapshot():
    p = np.array([1.0, 2.0])
    s = SafetyState(
        p_ego=p,
        v_ego=[0, 0],
        p_others=np.zeros((0, 2)),
        v_others=np.zeros((0, 2)),
        action_matrix=np.eye(2),
        action_offset=[0, 0],
        action_low=[-1, -1],
        action_high=[1, 1],
        dt=0.1,
    )
    p[0] = 99.0
    assert s.p_ego[0] == 1.0
    with pytest.raises(ValueError):
        s.p_ego[0] = 3.0
    assert s.n_others == 0 and s.n_actions == 2
    assert s.mean_others.shape == (0, 2) and s.cov_others.shape == (0, 2, 2)


@pytest.mark.parametrize(
    ("field", "value", "err"),
    [
        ("p_ego", [0.0, np.nan], InvalidArgumentError),
        ("v_others", np.zeros((3, 2)), InvalidShapeError),
        ("action_low", [2.0], InvalidArgumentError),
        ("dt", 0.0, InvalidArgumentError),
        ("cov_others", np.array([[[1.0, 2.0], [2.0, 1.0]]] * 2), InvalidArgumentError),
    ],
)
def test_state_validation(field, value, err):
    s = make_state()
    kw = {f: getattr(s, f) for f in s.__dataclass_fields__}
    kw[field] = value
    with pytest.raises(err) as info:
        SafetyState(**kw)
    assert info.value.argument == field


@pytest.mark.parametrize(
    ("cfg", "gains"),
    [
        (FilterConfig(order=1, dt=0.2, eta=0.95), dict(order=1, alpha=0.75, dt=0.2)),
        (
            FilterConfig(order=2, alpha1=3.0, alpha2=5.0, eta=0.95),
            dict(order=2, alpha1=3.0, alpha2=5.0),
        ),
    ],
)
def test_constraints_from_state_is_pairwise_constraints_on_the_state(cfg, gains):
    s = make_state()
    s = SafetyState(
        **{**s.__dict__, "accel_others": np.array([[0.5, -0.2], [1.0, 0.3]])}
    )
    A, b = constraints_from_state(s, cfg)
    A2, b2 = pairwise_constraints(
        s.p_ego,
        s.v_ego,
        s.p_others,
        s.v_others,
        r_safe=8.0,
        eta=0.95,
        mean_others=s.mean_others,
        cov_others=s.cov_others,
        accel_others=s.accel_others,
        action_map=(s.action_matrix, s.action_offset),
        **gains,
    )
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_array_equal(b, b2)


@pytest.mark.parametrize("mode", ["coupled", "decoupled"])
def test_batched_rows_pad_states_with_fewer_vehicles(mode):
    cfg = FilterConfig(mode=mode)
    states = [make_state(k=2, seed=1), make_state(k=0, seed=2), make_state(k=1, seed=3)]
    A, b, valid = constraints_from_states(states, cfg)
    per = 1 if mode == "coupled" else 2
    assert A.shape == (3, 2 * per, 1) and valid.shape == (3, 2 * per)
    for i, s in enumerate(states):
        Ai, bi = constraints_from_state(s, cfg)
        np.testing.assert_allclose(A[i][valid[i]], Ai, atol=1e-12)
        np.testing.assert_allclose(b[i][valid[i]], bi, atol=1e-9)
        np.testing.assert_array_equal(A[i][~valid[i]], 0.0)
        assert np.all(b[i][~valid[i]] > 0)  # padding rows are inactive
    assert valid.sum() == 3 * per


def test_filter_config_validation_and_typos():
    assert FilterConfig().alpha == 0.75 and FilterConfig().dt == 0.01
    with pytest.raises(InvalidArgumentError) as info:
        FilterConfig.from_dict({"alpah": 1.0})
    assert info.value.argument == "alpah"
    with pytest.raises(InvalidArgumentError):
        FilterConfig().replace(etaa=0.9)
    assert FilterConfig().replace(eta=0.9).eta == 0.9
    for kw, name in [({"eta": 1.2}, "eta"), ({"mode": "x"}, "mode"), ({"dt": 0}, "dt")]:
        with pytest.raises(InvalidArgumentError) as info:
            FilterConfig(**kw)
        assert info.value.argument == name
    with pytest.raises(TypeError):
        FilterConfig(alpah=1.0)  # type: ignore[call-arg]


_REQUIRED = (
    "p_ego", "v_ego", "p_others", "v_others", "action_matrix", "action_offset",
    "action_low", "action_high",
)  # fmt: skip


def _fields(**changes):
    s = make_state()
    return {**{f: getattr(s, f) for f in s.__dataclass_fields__}, **changes}


@pytest.mark.parametrize("field", _REQUIRED)
def test_a_required_field_given_none_is_named(field):
    with pytest.raises(InvalidTypeError) as info:
        SafetyState(**_fields(**{field: None}))
    assert info.value.argument == field and "required" in str(info.value)


def test_the_egos_noise_given_none_is_omitted():
    s = SafetyState(**_fields(mean_ego=None, cov_ego=None))
    np.testing.assert_array_equal(s.mean_ego, np.zeros(2))
    np.testing.assert_array_equal(s.cov_ego, np.zeros((2, 2)))


@pytest.mark.parametrize(
    "value", [["0", "0"], [1.0 + 2.0j, 0.0], np.array([0.0, 1.0], dtype=object)]
)
def test_numbers_that_are_not_real_are_refused_not_converted(value):
    with pytest.raises(InvalidTypeError) as info:
        SafetyState(**_fields(p_ego=value))
    assert info.value.argument == "p_ego"


def test_a_path_without_length_is_refused():
    # All points equal: the look-ahead would have no direction to follow.
    with pytest.raises(InvalidArgumentError, match="no length") as info:
        SafetyState(**_fields(path=[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    assert info.value.argument == "path"
    SafetyState(**_fields(path=[[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]]))  # one segment


@pytest.mark.parametrize("value", [[np.nan, 0.0], [0.5, 1.0], ["yes", "no"]])
def test_yielding_flags_must_be_booleans(value):
    with pytest.raises(InvalidArgumentError) as info:
        SafetyState(**_fields(others_yield=value))
    assert info.value.argument == "others_yield"
    flags = SafetyState(**_fields(others_yield=[1, 0])).others_yield
    assert flags.dtype == bool and flags.tolist() == [True, False]


def test_a_vehicle_count_mismatch_names_p_others():
    with pytest.raises(InvalidShapeError, match="p_others, which has 0") as info:
        SafetyState(**_fields(p_others=np.zeros((0, 2))))
    assert info.value.argument == "v_others"


def test_an_all_zero_action_map_is_refused():
    with pytest.raises(InvalidArgumentError, match="all zero") as info:
        SafetyState(**_fields(action_matrix=np.zeros((2, 1))))
    assert info.value.argument == "action_matrix"
