"""``autorl._validate``: one validator, one message format (``Owner.field: must be …, got …``), one error type."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import pickle
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autorl._validate import choice, flag, from_dict, number, optional_number, positive_ints, rule, store_floats
from autorl.data import DDPGHERConfig
from autorl.distill import DistillConfig, KSweepConfig
from autorl.errors import AutorlError, ConfigError, SpecError
from autorl.latent import CVAEConfig, CVAENetworkConfig
from autorl.policy import CoupledCVAEConfig, EvaluationConfig, PolicyConfig
from autorl.run import CollectConfig, DatasetRef, RunSpec

NAN, INF = math.nan, math.inf


# -- rule() ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("bounds", "phrase"),
    [
        ({}, "must be a number"),
        ({"integer": True}, "must be an integer"),
        ({"gt": 0}, "must be a number > 0"),
        ({"ge": 0}, "must be a number ≥ 0"),
        ({"lt": 1}, "must be a number < 1"),
        ({"le": 1}, "must be a number ≤ 1"),
        ({"integer": True, "gt": 0}, "must be an integer > 0"),
        ({"integer": True, "ge": 1}, "must be an integer ≥ 1"),
        ({"integer": True, "lt": 10}, "must be an integer < 10"),
        ({"integer": True, "le": 10}, "must be an integer ≤ 10"),
        ({"gt": 0, "lt": 1}, "must be in (0, 1)"),
        ({"gt": 0, "le": 1}, "must be in (0, 1]"),
        ({"ge": 0, "lt": 1}, "must be in [0, 1)"),
        ({"ge": 0, "le": 1}, "must be in [0, 1]"),
        ({"integer": True, "ge": 1, "le": 5}, "must be an integer in [1, 5]"),
        ({"integer": True, "gt": 0, "lt": 5}, "must be an integer in (0, 5)"),
        # floats print with :g, so 0.0 and 1.0 read like the ints
        ({"gt": 0.0, "le": 1.0}, "must be in (0, 1]"),
        ({"gt": 0.5}, "must be a number > 0.5"),
        ({"ge": 1e-8}, "must be a number ≥ 1e-08"),
        ({"le": 2**32 - 1, "integer": True, "ge": 0}, "must be an integer in [0, 4294967295]"),
    ],
)
def test_rule_phrases(bounds: dict[str, Any], phrase: str) -> None:
    assert rule(**bounds) == phrase


def test_rule_is_the_problem_of_the_error() -> None:
    with pytest.raises(ConfigError) as info:
        number("O", "f", 7, integer=True, ge=1, le=5)
    assert info.value.problem == rule(integer=True, ge=1, le=5)


# -- number() -------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0, 1, 2.5, -3, 1e300, -0.0])
def test_number_returns_valid_values_unchanged(value: float) -> None:
    assert number("O", "f", value) is value


def test_number_accepts_float_subclasses() -> None:
    v = np.float64(0.5)
    assert number("O", "f", v, gt=0, le=1) is v


@pytest.mark.parametrize("value", [True, False, "1", "abc", None, [1], (1,), {"a": 1}, 1j, NAN, INF, -INF])
def test_number_rejects_non_numbers_and_non_finite(value: Any) -> None:
    with pytest.raises(ConfigError) as info:
        number("Own", "fld", value)
    err = info.value
    assert (err.owner, err.field, err.problem) == ("Own", "fld", "must be a number")
    assert err.value is value
    assert str(err) == f"Own.fld: must be a number, got {value!r}"


@pytest.mark.parametrize("value", [True, False, 1.0, 2.5, "3", NAN, INF])
def test_number_integer_mode_rejects_floats_bools_strings(value: Any) -> None:
    with pytest.raises(ConfigError, match=r"^Own\.fld: must be an integer ≥ 1, got "):
        number("Own", "fld", value, integer=True, ge=1)


@pytest.mark.parametrize("value", [1, 5, 10**15])
def test_number_integer_mode_accepts_ints(value: int) -> None:
    assert number("O", "f", value, integer=True, ge=1) == value


@pytest.mark.parametrize(
    ("bounds", "inside", "edge", "outside"),
    [
        # the edge value is accepted iff the bound is inclusive
        ({"gt": 0}, 1e-300, (0, False), -1e-300),
        ({"ge": 0}, 1e-300, (0, True), -1e-300),
        ({"lt": 1}, 1 - 1e-12, (1, False), 1 + 1e-12),
        ({"le": 1}, 1 - 1e-12, (1, True), 1 + 1e-12),
        ({"gt": 0.5}, 0.5000001, (0.5, False), 0.4999999),
        ({"ge": -2}, -1.999, (-2, True), -2.001),
        ({"integer": True, "gt": 3}, 4, (3, False), 2),
        ({"integer": True, "ge": 3}, 4, (3, True), 2),
        ({"integer": True, "lt": 3}, 2, (3, False), 4),
        ({"integer": True, "le": 3}, 2, (3, True), 4),
    ],
)
def test_number_bounds_inclusive_and_exclusive_at_the_edge(
    bounds: dict[str, Any], inside: float, edge: tuple[float, bool], outside: float
) -> None:
    assert number("O", "f", inside, **bounds) == inside
    with pytest.raises(ConfigError):
        number("O", "f", outside, **bounds)
    value, accepted = edge
    if accepted:
        assert number("O", "f", value, **bounds) == value
    else:
        with pytest.raises(ConfigError, match=re.escape(f"{rule(**bounds)}, got {value!r}")):
            number("O", "f", value, **bounds)


@pytest.mark.parametrize(
    ("value", "ok"),
    [(0.0, False), (1e-9, True), (0.5, True), (1.0, True), (1.0000001, False), (1, True), (0, False)],
)
def test_number_two_sided_range(value: float, ok: bool) -> None:
    if ok:
        assert number("DistillConfig", "alpha", value, gt=0, le=1) == value
    else:
        with pytest.raises(ConfigError) as info:
            number("DistillConfig", "alpha", value, gt=0, le=1)
        assert str(info.value) == f"DistillConfig.alpha: must be in (0, 1], got {value!r}"


def test_number_huge_int_is_not_an_overflow_error() -> None:
    with contextlib.suppress(ConfigError):  # rejecting it as out of range would be acceptable too
        number("O", "f", 10**400, integer=True, ge=1)
    with pytest.raises(ConfigError):
        number("O", "f", -(10**400), integer=True, ge=1)


# -- optional_number() ----------------------------------------------------------------------
def test_optional_number_accepts_none_and_valid() -> None:
    assert optional_number("O", "f", None, integer=True, ge=1) is None
    assert optional_number("O", "f", 3, integer=True, ge=1) == 3


@pytest.mark.parametrize("value", [0, -1, 2.5, "x", True, NAN])
def test_optional_number_message_says_or_none(value: Any) -> None:
    with pytest.raises(ConfigError) as info:
        optional_number("O", "f", value, integer=True, ge=1)
    err = info.value
    assert err.problem == "must be an integer ≥ 1 or None"
    assert str(err) == f"O.f: must be an integer ≥ 1 or None, got {value!r}"
    assert err.__cause__ is None
    assert err.__suppress_context__  # raised "from None": one error, not a chain


# -- choice() / flag() ----------------------------------------------------------------------
def test_choice_accepts_members_and_names_the_options() -> None:
    assert choice("O", "f", "b", ("a", "b")) == "b"
    assert choice("O", "f", "k", {"k": 1, "j": 2}) == "k"  # any iterable, e.g. a dict's keys
    with pytest.raises(ConfigError) as info:
        choice("O", "f", "c", ["a", "b"])
    assert str(info.value) == "O.f: must be one of a, b, got 'c'"


def test_choice_works_with_a_generator_and_rejects_bools_posing_as_ints() -> None:
    assert choice("O", "f", 2, (i for i in (1, 2))) == 2
    with pytest.raises(ConfigError, match="must be one of 1, 2, got True"):
        choice("O", "f", True, (1, 2))


@pytest.mark.parametrize("value", [True, False])
def test_flag_accepts_bools(value: bool) -> None:
    assert flag("O", "f", value) is value


@pytest.mark.parametrize("value", [1, 0, "true", "false", None, 1.0])
def test_flag_rejects_non_bools(value: Any) -> None:
    with pytest.raises(ConfigError) as info:
        flag("O", "f", value)
    assert str(info.value) == f"O.f: must be true or false, got {value!r}"


# -- positive_ints() ------------------------------------------------------------------------
@pytest.mark.parametrize(("value", "expected"), [([16], (16,)), ((256, 256), (256, 256)), ([1, 2, 3], (1, 2, 3))])
def test_positive_ints_returns_a_tuple(value: Any, expected: tuple[int, ...]) -> None:
    out = positive_ints("O", "hidden_units", value)
    assert out == expected
    assert isinstance(out, tuple)


@pytest.mark.parametrize("value", [[], (), [0], [16, -1], [True], [1.0], [16, "8"], "16", 16, None, {16}])
def test_positive_ints_rejects(value: Any) -> None:
    with pytest.raises(ConfigError) as info:
        positive_ints("O", "hidden_units", value)
    assert str(info.value) == f"O.hidden_units: must be a non-empty list of integers ≥ 1, got {value!r}"


# -- store_floats() -------------------------------------------------------------------------
@dataclass(frozen=True)
class _Floats:
    a: Any
    b: Any
    c: Any = None
    d: Any = 1


def test_store_floats_turns_ints_into_floats_only() -> None:
    obj = _Floats(a=1, b=True, c=None)
    store_floats(obj, ("a", "b", "c"))
    assert type(obj.a) is float
    assert obj.a == 1.0
    assert obj.b is True  # bools are not numbers here
    assert obj.c is None
    assert type(obj.d) is int  # not named: untouched


def test_store_floats_keeps_floats_and_others() -> None:
    obj = _Floats(a=2.5, b="x")
    store_floats(obj, ("a", "b"))
    assert (obj.a, obj.b) == (2.5, "x")


def test_store_floats_makes_int_and_float_configs_equal() -> None:
    assert PolicyConfig(gamma=1) == PolicyConfig(gamma=1.0)
    assert type(PolicyConfig(gamma=1).gamma) is float
    assert type(DistillConfig(alpha=1).alpha) is float


# -- from_dict() ----------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class _Cfg:
    a: int = 1
    b: str = "x"

    def __post_init__(self) -> None:
        number("_Cfg", "a", self.a, integer=True, ge=1)


def test_from_dict_round_trip_and_schema() -> None:
    assert from_dict(_Cfg, {"schema": 3, "a": 2, "b": "y"}, schema=3) == _Cfg(a=2, b="y")
    assert from_dict(_Cfg, {"a": 2}, schema=3) == _Cfg(a=2)  # no schema key: taken as current


def test_from_dict_does_not_mutate_its_input() -> None:
    data = {"schema": 3, "a": 2}
    from_dict(_Cfg, data, schema=3)
    assert data == {"schema": 3, "a": 2}


def test_from_dict_schema_mismatch() -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(_Cfg, {"schema": 2, "a": 2}, schema=3)
    err = info.value
    assert (err.owner, err.field, err.value) == ("_Cfg", "schema", 2)
    assert str(err) == "_Cfg.schema: must be 3 (this autorl's layout), got 2"


def test_from_dict_names_the_unknown_key() -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(_Cfg, {"schema": 3, "zeta": 1, "alpha": 1}, schema=3)
    err = info.value
    assert err.field == "alpha"  # the first, sorted
    assert str(err) == "_Cfg.alpha: unknown field; known: a, b"


def test_from_dict_invalid_value_is_the_config_s_error() -> None:
    with pytest.raises(ConfigError, match=r"^_Cfg\.a: must be an integer ≥ 1, got 0$"):
        from_dict(_Cfg, {"a": 0}, schema=3)


@pytest.mark.parametrize(
    "config",
    [
        DistillConfig(alpha=0.3, k=7, seed=3),
        CVAEConfig(fixed_steps=20, hidden_units=(16, 8), optimizer_kwargs={"weight_decay": 1e-4}),
        CVAEConfig(delta=0.03, window=50, patience=3, max_steps=500),
        PolicyConfig(gamma=0.95, clip_grad_norm=1.0, activation="tanh"),
        CoupledCVAEConfig(hidden_units=(16,), warmup_steps=5),
        EvaluationConfig(n_seeds=2, n_episodes=3, vectorization="sync"),
        DDPGHERConfig(seed=2, medium_window=(0.5, 0.8), medium_target=0.6),
        KSweepConfig(ks=(2, 4), distill=DistillConfig(alpha=0.4)),
    ],
    ids=lambda c: type(c).__name__,
)
def test_configs_round_trip_through_to_dict(config: Any) -> None:
    import json

    data = json.loads(json.dumps(config.to_dict()))  # JSON-able, and what a file gives back
    assert type(config).from_dict(data) == config


@pytest.mark.parametrize("cls", [DistillConfig, PolicyConfig, EvaluationConfig, CVAEConfig, DDPGHERConfig])
def test_configs_from_dict_name_unknown_keys_and_schema(cls: Any) -> None:
    data = cls().to_dict()
    with pytest.raises(ConfigError, match=rf"^{cls.__name__}\.bogus: unknown field; known: "):
        cls.from_dict({**data, "bogus": 1})
    with pytest.raises(ConfigError, match=rf"^{cls.__name__}\.schema: must be \d+ \(this autorl's layout\), got 99$"):
        cls.from_dict({**data, "schema": 99})


# -- ConfigError ----------------------------------------------------------------------------
def test_config_error_parts_detail_and_at() -> None:
    err = ConfigError("DistillConfig", "k", "must be an integer ≥ 1", 0)
    assert str(err) == "DistillConfig.k: must be an integer ≥ 1, got 0"
    assert err.detail == "must be an integer ≥ 1, got 0"
    assert err.at("distill.k") == "distill.k: must be an integer ≥ 1, got 0"
    assert isinstance(err, SpecError)
    assert isinstance(err, AutorlError)


def test_config_error_without_value_has_no_got() -> None:
    err = ConfigError("RunSpec", "distill", "must be None for the coupled baseline")
    assert str(err) == "RunSpec.distill: must be None for the coupled baseline"
    assert err.detail == "must be None for the coupled baseline"
    # ``None`` is a value (shown), unlike the "no value" default
    assert str(ConfigError("O", "f", "must be set", None)) == "O.f: must be set, got None"


@pytest.mark.parametrize(
    "err",
    [
        ConfigError("DistillConfig", "k", "must be an integer ≥ 1", 0),
        ConfigError("RunSpec", "distill", "must be None for the coupled baseline"),
        ConfigError("O", "f", "must be a number", None),
        ConfigError("O", "f", "must be a number", [1, "x"]),
    ],
)
def test_config_error_pickles(err: ConfigError) -> None:
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is ConfigError
    assert (back.owner, back.field, back.problem, back.value) == (err.owner, err.field, err.problem, err.value)
    assert str(back) == str(err)
    assert back.args == err.args


def test_config_error_from_a_config_pickles() -> None:
    with pytest.raises(ConfigError) as info:
        PolicyConfig(gamma=NAN)
    back = pickle.loads(pickle.dumps(info.value))
    assert str(back) == "PolicyConfig.gamma: must be in (0, 1], got nan"
    assert math.isnan(back.value)


# -- every config shares the format (property) ----------------------------------------------
_DATASET = DatasetRef(path="reach.h5", task="FetchReachDense")
_REQUIRED: dict[type, dict[str, Any]] = {
    RunSpec: {"dataset": _DATASET, "distill": None, "cvae": CVAEConfig(), "steps": 10},
    DatasetRef: {"path": "reach.h5", "task": "FetchReachDense"},
}
CONFIGS = (
    DistillConfig,
    KSweepConfig,
    CVAEConfig,
    CVAENetworkConfig,
    PolicyConfig,
    CoupledCVAEConfig,
    EvaluationConfig,
    CollectConfig,
    DatasetRef,
    RunSpec,
    DDPGHERConfig,
)
KNOWN_GAPS: set[tuple[type, str]] = set()


def _numeric_fields(cls: type) -> list[str]:
    """Fields whose default is a number, or ``None`` with an int/float annotation."""
    obj = cls(**_REQUIRED.get(cls, {}))
    out = []
    for f in dataclasses.fields(cls):
        value, annotation = getattr(obj, f.name), str(f.type)
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        optional = value is None and re.search(r"\b(int|float)\b", annotation) and "tuple" not in annotation
        if numeric or optional:
            out.append(f.name)
    return out


FIELDS = [(cls, name) for cls in CONFIGS for name in _numeric_fields(cls)]
TABLE = [(cls, name) for cls, name in FIELDS if (cls, name) not in KNOWN_GAPS] + [(DatasetRef, "path")]

# invalid for every numeric field of every config (all are ≥ 0 or > 0, and finite)
ALWAYS_BAD = st.one_of(
    st.sampled_from([-1, -1.5, NAN, INF, -INF, "x", "1", "", [1], {"a": 1}]),
    st.integers(min_value=-(2**62), max_value=-1),
    st.floats(max_value=-1e-6, allow_nan=False),
    st.text(max_size=3),
)
# valid for some fields, invalid for others
MAYBE_BAD = st.sampled_from([0, 0.0, 0.5, 1, 1.0, 2, 2.5, True, False, None])
PATH_BAD = st.sampled_from([-1, 0, NAN, None, "", [1], b"x.h5"])


def test_the_property_table_covers_every_config() -> None:
    covered = {cls for cls, _ in TABLE}
    assert covered == set(CONFIGS)
    assert len(FIELDS) >= 70  # the numeric fields found by _numeric_fields (guards the enumeration)
    for must in [
        (DistillConfig, "alpha"),
        (KSweepConfig, "max_points"),
        (CVAEConfig, "fixed_steps"),
        (PolicyConfig, "clip_grad_norm"),
        (CoupledCVAEConfig, "warmup_fraction"),
        (EvaluationConfig, "n_envs"),
        (CollectConfig, "timesteps"),
        (RunSpec, "eval_every"),
        (DDPGHERConfig, "learning_starts"),
    ]:
        assert must in TABLE


def _same(a: Any, b: Any) -> bool:
    return (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)) or a == b


@settings(max_examples=300, deadline=None)
@given(entry=st.sampled_from(TABLE), data=st.data())
def test_every_config_raises_one_format_for_a_bad_field(entry: tuple[type, str], data: st.DataObject) -> None:
    cls, name = entry
    base = _REQUIRED.get(cls, {})
    always = PATH_BAD if (cls, name) == (DatasetRef, "path") else ALWAYS_BAD
    bad = data.draw(st.one_of(always.map(lambda v: (v, True)), MAYBE_BAD.map(lambda v: (v, False))), label="bad")
    value, must_fail = bad
    error: ConfigError | None = None
    try:
        cls(**{**base, name: value})
    except ConfigError as exc:  # anything else escapes and fails the test
        error = exc
    if error is None:
        assert not must_fail, f"{cls.__name__}({name}={value!r}) was accepted"
        return
    msg = str(error)
    assert error.owner == cls.__name__
    assert msg == f"{error.owner}.{error.field}: {error.detail}"
    assert error.field in {f.name for f in dataclasses.fields(cls)}
    if must_fail:  # an invalid value on its own: the error names that very field and value
        assert msg.startswith(f"{cls.__name__}.{name}: "), msg
        assert error.problem.startswith("must be")
        assert _same(error.value, value)  # (-1 may come back as -1.0: ints of float fields are stored as floats)


@pytest.mark.parametrize(("name", "value"), [("seed", -1), ("seed", "x"), ("eval_seed", NAN), ("medium_target", "x")])
def test_ddpg_her_config_gaps(name: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^DDPGHERConfig\.{name}: must be"):
        DDPGHERConfig(**{name: value})
