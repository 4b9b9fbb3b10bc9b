"""The config: typed, frozen, strict about keys and types, and round-trips through TOML."""

import dataclasses

import pytest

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
    ({"env": {"frame_height": 8}}, "at least 16 pixels"),
    ({"env": {"camera": {"lookat": [0.0, 1.0]}}}, "must have 3 items"),
    ({"algo": "gaifo", "observer": {"joint_weight": 0.5}}, "'observer.joint_weight' trains a state observer"),
    ({"observer": {"joint_weight": 0.5}, "discriminator": {"absorbing_state": True}},
     "'observer.joint_weight' cannot be combined with discriminator.absorbing_state"),
    ({"algo": "tcn", "discriminator": {"absorbing_state": True}},
     "'discriminator.absorbing_state' needs a discriminator over states (gaifo, vgaifo-so, control-untrained-d), not tcn"),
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
