"""The config: typed, frozen, strict about keys and types, and round-trips through TOML."""

import argparse
import dataclasses
import math
import re

import pytest

from vgaifoso_core import config
from vgaifoso_core.config import ConfigError, TrainConfig, from_dict, load_toml, to_toml
from vgaifoso_core.inputs import config_assignment


def test_defaults_and_derived_values():
    cfg = TrainConfig()
    assert cfg.batch_steps == cfg.ppo.rollout_steps * cfg.env.num_envs == 2048
    assert cfg.num_iterations == -(-cfg.total_steps // 2048)
    assert cfg.ppo_minibatch_size == 64
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


def test_toml_round_trip(tmp_path):
    cfg = from_dict({"algo": "gaifo", "seed": 3, "env": {"id": "Hopper-v5", "camera": {"distance": 2.5}},
                     "ppo": {"hidden_sizes": [32, 32]}})
    path = tmp_path / "c.toml"
    path.write_text(to_toml(cfg))
    again = load_toml(path)
    assert again == cfg
    assert again.ppo.hidden_sizes == (32, 32) and again.env.camera.distance == 2.5


@pytest.mark.parametrize("table, phrase", [
    ({"sede": 1}, "unknown config key 'sede'"),
    ({"ppo": {"lr": 1e-3}}, "unknown config key 'ppo.lr'"),
    ({"seed": "one"}, "'seed' must be an integer"),
    ({"seed": True}, "'seed' must be an integer"),
    ({"ppo": {"learning_rate": "fast"}}, "'ppo.learning_rate' must be a number"),
    ({"ppo": {"hidden_sizes": 64}}, "'ppo.hidden_sizes' must be a list"),
    ({"env": {"fixed_horizon": 1}}, "'env.fixed_horizon' must be true or false"),
    ({"env": "Hopper-v5"}, "'env' must be a table"),
    ({"algo": "gail"}, "'algo' must be one of"),
    ({"ppo": {"minibatches": 3}}, "must divide the batch"),
    ({"env": {"frame_height": 8}}, "'env.frame_height' must be a finite number in"),
    ({"env": {"camera": {"lookat": [0.0, 1.0]}}}, "must have 3 items"),
    ({"algo": "gaifo", "observer": {"joint_weight": 0.5}}, "'observer.joint_weight' trains a state observer"),
    ({"observer": {"joint_weight": 0.5}, "discriminator": {"absorbing_state": True}},
     "'observer.joint_weight' cannot be combined with discriminator.absorbing_state"),
    ({"algo": "tcn", "discriminator": {"absorbing_state": True}},
     "'discriminator.absorbing_state' needs a discriminator over states (vgaifo-so, gaifo, control-untrained-d), not tcn"),
])
def test_bad_keys_and_types_are_refused_with_the_key_named(table, phrase):
    with pytest.raises(ConfigError, match=phrase.replace("(", r"\(").replace(")", r"\)")):
        from_dict(table)


def test_load_toml_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(bad)


def test_overrides_keep_the_base():
    base = from_dict({"seed": 5, "ppo": {"epochs": 4}})
    cfg = from_dict({"ppo": {"gamma": 0.9}}, base)
    assert (cfg.seed, cfg.ppo.epochs, cfg.ppo.gamma) == (5, 4, 0.9)


@pytest.mark.parametrize("text, key, value", [
    ("ppo.init_log_std=-0.5", "ppo.init_log_std", -0.5),
    ("total_steps=1000", "total_steps", 1000),
    ("env.fixed_horizon=true", "env.fixed_horizon", True),
    ("ppo.hidden_sizes=[64, 64]", "ppo.hidden_sizes", [64, 64]),
    ("env.id=Hopper-v5", "env.id", "Hopper-v5"),  # a bare word: a string
    ('env.id="Walker2d-v5"', "env.id", "Walker2d-v5"),
])
def test_a_set_flag_reads_its_value_as_toml_or_else_a_string(text, key, value):
    assert config_assignment(text) == (key, value)


@pytest.mark.parametrize("text", ["ppo.epochs", "=3", "ppo..epochs=3", ".epochs=3"])
def test_a_set_flag_without_a_dotted_key_and_a_value_is_refused(text):
    with pytest.raises(argparse.ArgumentTypeError, match="expected KEY=VALUE"):
        config_assignment(text)


def test_assignments_set_nested_keys_on_the_base_and_the_last_one_wins():
    base = from_dict({"seed": 5, "ppo": {"epochs": 4}})
    cfg = config.from_assignments([("ppo.gamma", 0.9), ("ppo.init_log_std", -0.5), ("ppo.gamma", 0.95),
                                   ("env.id", "Hopper-v5")], base)
    assert (cfg.seed, cfg.ppo.epochs, cfg.ppo.gamma, cfg.ppo.init_log_std, cfg.env.id) == (5, 4, 0.95, -0.5, "Hopper-v5")
    assert cfg.env.num_envs == base.env.num_envs


@pytest.mark.parametrize("pairs, phrase", [
    ([("ppo.learning_rat", 0.1)], "unknown config key 'ppo.learning_rat'"),
    ([("ppo.epochs", "two")], "config key 'ppo.epochs' must be an integer"),
    ([("ppo", 1)], "config key 'ppo' must be a table"),
    ([("ppo.gamma", 0.9), ("ppo.gamma.x", 1)], "config key 'ppo.gamma' is given a value and keys below it"),
    ([("ppo.gamma.x", 1), ("ppo.gamma", 0.9)], "config key 'ppo.gamma' is given a value and keys below it"),
])
def test_bad_assignments_are_refused_with_the_key_named(pairs, phrase):
    with pytest.raises(ConfigError, match=re.escape(phrase)):
        config.from_assignments(pairs, TrainConfig())


def _numeric_keys() -> dict[str, type]:
    """Every numeric key of TrainConfig's sections (a list's items included), unset optional ones too."""
    import typing

    def walk(cls: type, prefix: str) -> dict[str, type]:
        out: dict[str, type] = {}
        for name, hint in typing.get_type_hints(cls).items():
            args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
            inner = typing.get_args(args[0])[0] if typing.get_origin(args[0]) is tuple else args[0]
            if dataclasses.is_dataclass(inner):
                out.update(walk(inner, f"{prefix}{name}."))
            elif inner in (int, float):
                out[prefix + name] = inner
        return out

    return walk(TrainConfig, "")


def _table(key: str, value: object) -> dict:
    """The nested TOML table setting `key` to `value` (a list key: a list of that one item, or three
    for the camera's lookat point)."""
    default = TrainConfig()
    for part in key.split("."):
        default = getattr(default, part, None)
    if isinstance(default, tuple) or key == "env.camera.lookat":
        value = [value] * (3 if key == "env.camera.lookat" else 1)
    table: dict = {}
    node = table
    *sections, last = key.split(".")
    for section in sections:
        node = node.setdefault(section, {})
    node[last] = value
    return table


def test_every_numeric_key_has_a_range_that_holds_its_default():
    keys = _numeric_keys()
    assert len(keys) > 60 and set(keys) == set(config.RANGES)
    for key, value in config.numeric_fields(TrainConfig()):
        assert config.RANGES[key].holds(value), key


@pytest.mark.parametrize("key", sorted(config.RANGES))
def test_every_numeric_key_refuses_nan_inf_and_values_beyond_its_range(key):
    """Just outside each end, nan and inf: each refused with the key named, before any run exists."""
    rng = config.RANGES[key]
    is_int = _numeric_keys()[key] is int
    step = 1 if is_int else abs(rng.hi) * 1e-6 + 1e-9
    bad = [rng.hi + step, (rng.lo if rng.lo_open else rng.lo - step)]
    if not is_int:
        bad += [math.nan, math.inf, -math.inf]
    for value in bad:
        with pytest.raises(ConfigError, match=re.escape(f"'{key}'")):
            config.from_dict(_table(key, int(value) if is_int else value))
