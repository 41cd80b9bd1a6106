"""Spec sections that validate into the stages' own configs, their one-line errors, ``read_yaml``, ``DatasetSpec``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import pytest
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

from autorl.distill import DistillConfig
from autorl.errors import ConfigError, SpecError
from autorl.latent import CVAEConfig
from autorl.policy import PolicyConfig
from autorl.run import CollectConfig
from autorl.run._sections import CONFIG_FIELD, ConfigSection, DatasetSpec, config_error, format_errors, read_yaml


class M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    d: Annotated[DistillConfig, ConfigSection(DistillConfig, exclude=("alpha",))]
    c: Annotated[
        CVAEConfig | None,
        ConfigSection(
            CVAEConfig, include=("hidden_units", "delta", "fixed_steps"), defaults={"fixed_steps": 7}, nullable=True
        ),
    ] = None
    p: Annotated[PolicyConfig, ConfigSection(PolicyConfig, defaults={"batch_size": 16})] = PolicyConfig()


def _error(data: Any, model: type[BaseModel] = M) -> str:
    with pytest.raises(ValidationError) as info:
        model.model_validate(data)
    return format_errors(info.value, hidden=lambda _s: False, messages={})


# -- validating into the config -------------------------------------------------------------
def test_a_mapping_validates_into_the_config() -> None:
    m = M.model_validate({"d": {"k": 5, "tau": 0.1}})
    assert type(m.d) is DistillConfig
    assert m.d == DistillConfig(k=5, tau=0.1)
    assert m.c is None


def test_an_empty_or_null_section_is_the_config_s_defaults() -> None:
    assert M.model_validate({"d": {}}).d == DistillConfig()
    assert M.model_validate({"d": None}).d == DistillConfig()  # not nullable: null means "defaults"


def test_a_config_instance_passes_through() -> None:
    cfg = DistillConfig(k=9)
    assert M(d=cfg).d is cfg


def test_lists_become_tuples() -> None:
    m = M.model_validate({"d": {}, "c": {"hidden_units": [8, 8]}})
    assert m.c is not None
    assert m.c.hidden_units == (8, 8)


def test_schema_key_is_tolerated() -> None:
    # a config's own to_dict output (with its ``schema``) can be pasted as a section
    data = {k: v for k, v in DistillConfig(k=3).to_dict().items() if k != "alpha"}
    assert "schema" in data
    assert M.model_validate({"d": data}).d == DistillConfig(k=3)


# -- errors: one line, with the key path ----------------------------------------------------
def test_unknown_key_names_its_path() -> None:
    msg = _error({"d": {"alpha": 0.3}})
    assert msg == "d.alpha: unknown key; known: k, w_tq, w_saco, tau, min_length, gamma, seed, chunk_size, n_passes"
    assert "\n" not in msg
    assert _error({"d": {"kk": 3}}).startswith("d.kk: unknown key; known: k, ")


def test_bad_value_is_repathed_from_the_config_error() -> None:
    assert _error({"d": {"k": 0}}) == "d.k: must be an integer ≥ 1, got 0"
    assert _error({"d": {"tau": "x"}}) == "d.tau: must be a number > 0, got 'x'"
    assert _error({"d": {}, "p": {"gamma": 1.5}}) == "p.gamma: must be in (0, 1], got 1.5"


def test_the_error_carries_the_config_error_parts() -> None:
    with pytest.raises(ValidationError) as info:
        M.model_validate({"d": {"k": 0}})
    (err,) = info.value.errors()
    assert err["type"] == CONFIG_FIELD
    assert err["loc"] == ("d",)
    assert err["ctx"] == {"field": "k", "message": "must be an integer ≥ 1, got 0"}


def test_several_problems_are_joined_in_one_line() -> None:
    msg = _error({"d": {"k": 0}, "c": {"window": 3}})
    assert msg == "d.k: must be an integer ≥ 1, got 0; c.window: unknown key; known: hidden_units, delta, fixed_steps"


def test_a_non_mapping_section() -> None:
    assert _error({"d": 3}) == "d: must be a mapping, got int"
    assert _error({"d": [1, 2]}) == "d: must be a mapping, got list"


def test_pydantic_s_own_errors_keep_their_path() -> None:
    assert _error({}) == "d: Field required"
    assert _error({"d": {}, "x": 1}) == "x: Extra inputs are not permitted"


# -- include / exclude / defaults / nullable ------------------------------------------------
def test_include_limits_the_keys() -> None:
    assert _error({"d": {}, "c": {"batch_size": 8}}).startswith("c.batch_size: unknown key; known: hidden_units, delta")
    m = M.model_validate({"d": {}, "c": {"delta": 0.1}})
    assert m.c is not None
    assert m.c.delta == 0.1


def test_defaults_apply_before_the_config_s_and_can_be_overridden() -> None:
    m = M.model_validate({"d": {}, "c": {}})
    assert m.c is not None
    assert m.c.fixed_steps == 7  # the section's default, not CVAEConfig's None
    assert m.c.mode == "fixed"
    m2 = M.model_validate({"d": {}, "c": {"fixed_steps": 3}})
    assert m2.c is not None
    assert m2.c.fixed_steps == 3
    assert M.model_validate({"d": {}, "p": {}}).p.batch_size == 16
    assert M.model_validate({"d": {}, "p": {"batch_size": 4}}).p.batch_size == 4


def test_defaults_may_set_excluded_fields() -> None:
    class E(BaseModel):
        d: Annotated[DistillConfig, ConfigSection(DistillConfig, exclude=("alpha",), defaults={"alpha": 0.25})]

    assert E.model_validate({"d": {"k": 4}}).d == DistillConfig(alpha=0.25, k=4)
    with pytest.raises(ValidationError):
        E.model_validate({"d": {"alpha": 0.5}})


def test_a_bad_default_is_reported_under_the_section() -> None:
    class B(BaseModel):
        d: Annotated[DistillConfig, ConfigSection(DistillConfig, defaults={"k": 0})]

    assert _error({"d": {}}, B) == "d.k: must be an integer ≥ 1, got 0"
    assert B.model_validate({"d": {"k": 2}}).d.k == 2


def test_nullable_section() -> None:
    assert M.model_validate({"d": {}, "c": None}).c is None
    assert M.model_validate({"d": {}}).c is None


# -- dumping --------------------------------------------------------------------------------
def test_dump_is_the_section_s_keys_only() -> None:
    m = M.model_validate({"d": {"k": 5}, "c": {"hidden_units": [8]}})
    dumped = m.model_dump(mode="json")
    assert "alpha" not in dumped["d"]
    assert "schema" not in dumped["d"]
    assert dumped["d"]["k"] == 5
    assert dumped["c"] == {"hidden_units": [8], "delta": 0.06, "fixed_steps": 7}
    assert dumped["p"]["batch_size"] == 100  # the default PolicyConfig(), dumped as it is


@pytest.mark.parametrize(
    "data",
    [
        {"d": {"k": 5, "tau": 0.1}},
        {"d": {}, "c": {"hidden_units": [8, 4], "delta": 0.2}},
        {"d": {"seed": 3}, "c": None, "p": {"gamma": 0.9, "clip_grad_norm": 2.0, "activation": "tanh"}},
    ],
)
def test_json_dump_round_trips(data: dict[str, Any]) -> None:
    import json

    m = M.model_validate(data)
    dumped = json.loads(json.dumps(m.model_dump(mode="json")))
    back = M.model_validate(dumped)
    assert back == m
    assert back.model_dump(mode="json") == dumped


def test_config_error_helper_overrides_the_field() -> None:
    err = config_error(ConfigError("DistillConfig", "k", "must be an integer ≥ 1", 0), field="distill_k")
    assert err.type == CONFIG_FIELD
    assert err.context == {"field": "distill_k", "message": "must be an integer ≥ 1, got 0"}
    assert config_error(ConfigError("O", "f", "p")).context == {"field": "f", "message": "p"}


# -- format_errors --------------------------------------------------------------------------
class N(BaseModel):
    n: int
    u: int | str = 0

    @field_validator("n")
    @classmethod
    def _non_negative(cls, value: int) -> int:
        if value < 0:
            raise ValueError("must be ≥ 0")
        return value

    @model_validator(mode="after")
    def _not_seven(self) -> N:
        if self.n == 7:
            raise ValueError("n: seven is not allowed")
        return self


def _n_error(data: Any, **kwargs: Any) -> str:
    with pytest.raises(ValidationError) as info:
        N.model_validate(data)
    return format_errors(info.value, **{"hidden": lambda _s: False, "messages": {}, **kwargs})


def test_format_errors_strips_value_error_prefix() -> None:
    assert _n_error({"n": -1}) == "n: must be ≥ 0"


def test_format_errors_model_validator_names_its_own_path() -> None:
    assert _n_error({"n": 7}) == "n: seven is not allowed"


def test_format_errors_messages_by_type() -> None:
    assert _n_error({"n": "x"}, messages={"int_parsing": lambda _ctx: "must be an integer"}) == "n: must be an integer"
    assert _n_error({"n": "x"}).startswith("n: Input should be a valid integer")


def test_format_errors_hidden_parts_and_dedup() -> None:
    shown = _n_error({"n": 1, "u": [1]})
    assert shown == "u.int: Input should be a valid integer; u.str: Input should be a valid string"
    hidden = _n_error({"n": 1, "u": [1]}, hidden=lambda s: s in {"int", "str"})
    assert hidden == "u: Input should be a valid integer; u: Input should be a valid string"
    same = _n_error(
        {"n": 1, "u": [1]},
        hidden=lambda s: s in {"int", "str"},
        messages={"int_type": lambda _c: "bad", "string_type": lambda _c: "bad"},
    )
    assert same == "u: bad"  # identical lines are reported once


# -- read_yaml ------------------------------------------------------------------------------
def test_read_yaml_returns_the_path_and_data(tmp_path: Path) -> None:
    path = tmp_path / "spec.yaml"
    path.write_text("name: t\ndistill:\n  k: 5\nlist: [1, 2]\n")
    p, data = read_yaml(str(path), what="study spec")
    assert p == path
    assert isinstance(p, Path)
    assert data == {"name": "t", "distill": {"k": 5}, "list": [1, 2]}


def test_read_yaml_empty_file_is_none(tmp_path: Path) -> None:
    (tmp_path / "e.yaml").write_text("")
    assert read_yaml(tmp_path / "e.yaml", what="spec")[1] is None


def test_read_yaml_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SpecError) as info:
        read_yaml(tmp_path / "nope.yaml", what="study spec")
    assert str(info.value) == f"{tmp_path / 'nope.yaml'}: no such study spec"
    with pytest.raises(SpecError, match="no such reproduction spec"):
        read_yaml(tmp_path, what="reproduction spec")  # a directory is not a spec file


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("a: 1\nb: 2\n  c: 3\n", 3),
        ("a: 1\nb: [1, 2\nc: 3\n", 3),
        ("a: 'open\n", 2),
        ("\t- a\n", 1),
        ("a: 1\n---\nb: 2\n", 2),  # several documents
        ("a: !!python/object:os.system x\n", 1),  # safe_load: no arbitrary objects
    ],
)
def test_read_yaml_invalid_yaml_names_the_line(tmp_path: Path, text: str, line: int) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        read_yaml(path, what="study spec")
    assert str(info.value) == f"{path}: not valid YAML (line {line})"
    assert info.value.__cause__ is None
    assert info.value.__suppress_context__


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("name: a\ntask: t\nname: b\n", "line 3: duplicate key 'name' at the top level"),
        ("latent:\n  delta: 0.1\n  window: 5\n  delta: 0.2\n", "line 4: duplicate key 'delta' in latent"),
        (
            "policy:\n  actor_learning_rate:\n    type: float\n    low: 0.1\n    low: 0.2\n",
            "line 5: duplicate key 'low' in policy.actor_learning_rate",
        ),
        ("sampler: {name: X, kwargs: {a: 1, a: 2}}\n", "line 1: duplicate key 'a' in sampler.kwargs"),
        ("runs:\n- {x: 1}\n- x: 1\n  y: 2\n  x: 3\n", "line 5: duplicate key 'x' in runs[1]"),
        ("a: 1\n'a': 2\n", "line 2: duplicate key 'a' at the top level"),  # quoting does not make it another key
    ],
)
def test_read_yaml_refuses_a_repeated_key_at_any_depth(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        read_yaml(path, what="study spec")
    assert str(info.value) == f"{path}: {expected}"


def test_read_yaml_keeps_merge_keys_and_distinct_keys(tmp_path: Path) -> None:
    path = tmp_path / "spec.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  x: 3\n1: a\n'1': b\n")
    assert read_yaml(path, what="spec")[1] == {"base": {"x": 1, "y": 2}, "other": {"x": 3, "y": 2}, 1: "a", "1": "b"}


def test_read_yaml_refuses_non_utf8_text(tmp_path: Path) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes("name: caf\u00e9\n".encode("latin-1"))
    with pytest.raises(SpecError) as info:
        read_yaml(path, what="study spec")
    assert str(info.value) == f"{path}: not UTF-8 text (byte 0xe9 at offset 9); save the file as UTF-8"
    assert info.value.__cause__ is None


# -- DatasetSpec ----------------------------------------------------------------------------
def test_dataset_spec_defaults_and_collect() -> None:
    spec = DatasetSpec()
    assert (spec.path, spec.collect) == (None, None)
    spec = DatasetSpec.model_validate({"path": "d.h5", "collect": {"episodes": 4, "seed": 2}})
    assert spec.path == "d.h5"
    assert spec.collect == CollectConfig(episodes=4, seed=2)
    assert DatasetSpec.model_validate({"collect": None}).collect is None
    assert DatasetSpec.model_validate({"collect": {}}).collect == CollectConfig()
    cfg = CollectConfig(episodes=2)
    assert DatasetSpec(collect=cfg).collect is cfg


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"collect": {"episodes": 0}}, "collect.episodes: must be an integer ≥ 1, got 0"),
        ({"collect": {"behaviour": "human"}}, "collect.behaviour: must be one of scripted, ddpg-her, sac, got 'human'"),
        ({"collect": {"workers": 0}}, "collect.workers: must be an integer ≥ 1 or None, got 0"),
        (
            {"collect": {"epsiodes": 4}},
            "collect.epsiodes: unknown key; known: behaviour, episodes, seed, workers, timesteps, agents, ddpg_her",
        ),
        ({"collect": "yes"}, "collect: must be a mapping, got str"),
        ({"pth": "d.h5"}, "pth: Extra inputs are not permitted"),
    ],
)
def test_dataset_spec_errors(data: dict[str, Any], message: str) -> None:
    assert _error(data, DatasetSpec) == message


def test_dataset_spec_nested_path() -> None:
    class Spec(BaseModel):
        dataset: DatasetSpec = DatasetSpec()

    assert (
        _error({"dataset": {"collect": {"episodes": 0}}}, Spec)
        == "dataset.collect.episodes: must be an integer ≥ 1, got 0"
    )


def test_dataset_spec_is_frozen_and_round_trips() -> None:
    spec = DatasetSpec.model_validate({"path": "d.h5", "collect": {"behaviour": "ddpg-her", "timesteps": 100}})
    with pytest.raises(ValidationError):
        spec.path = "other.h5"  # type: ignore[misc]
    dumped = spec.model_dump(mode="json")
    assert dumped == {
        "path": "d.h5",
        "collect": {"behaviour": "ddpg-her", "episodes": 300, "seed": 0, "workers": None, "timesteps": 100},
        "minari": None,
        "d3rlpy": None,
        "fingerprint": None,
    }
    assert DatasetSpec.model_validate(dumped) == spec
    assert DatasetSpec.model_validate(DatasetSpec().model_dump(mode="json")) == DatasetSpec()
