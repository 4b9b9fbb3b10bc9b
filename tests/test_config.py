"""The config: typed, frozen, strict about keys and types, and round-trips through TOML."""

import dataclasses
import math
import re

import pytest

from vgaifoso_core import config
from vgaifoso_core.config import ConfigError, TrainConfig, from_dict, load_toml, to_toml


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
