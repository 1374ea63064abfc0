"""Config keys, their documentation, parsing and validation."""

from __future__ import annotations

import json
import math

import pytest

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import apply_settings, config_from_dict, config_keys, config_to_dict
from bayesrl.experiments.policy_search import PolicySearchConfig


def test_every_key_is_documented_with_its_default() -> None:
    keys = {k.name: k for k in config_keys(PolicySearchConfig)}
    for name in ("env", "episodes", "episodes_per_policy", "horizon", "gamma", "cma_es.sigma0"):
        assert name in keys
    assert all(k.doc for k in keys.values()), [k.name for k in keys.values() if not k.doc]
    assert keys["episodes"].default == 200 and keys["episodes"].type is int
    assert keys["env"].type_name == "{mountain-car,acrobot,cartpole,arm,bicycle}"
    assert "Evaluation budget" in keys["episodes"].doc


def test_settings_are_parsed_by_type_and_nested() -> None:
    config = apply_settings(
        PolicySearchConfig(),
        {"env": "arm", "episodes": "50", "gamma": "0.9", "cma_es.sigma0": "0.25"},
    )
    assert config.env == "arm" and config.episodes == 50 and config.gamma == 0.9
    assert config.cma_es.sigma0 == 0.25
    assert config_from_dict(PolicySearchConfig, config_to_dict(config)) == config


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"episodez": "3"}, "unknown key 'episodez'"),
        ({"episodes": "many"}, "episodes='many' is not an integer"),
        ({"episodes": "-4"}, "episodes must be a positive integer, got -4"),
        ({"gamma": "1.5"}, r"gamma must lie in \[0.0, 1.0\], got 1.5"),
        ({"env": "pong"}, "env='pong' is not allowed; expected one of mountain-car"),
        ({"eval_every": "500"}, "eval_every must not exceed episodes"),
        ({"cma_es.sigma0": "x"}, "cma_es.sigma0='x' is not a number"),
        ({"bo.acq.lbfgs_maxiter": "lots"}, "bo.acq.lbfgs_maxiter='lots' is not an integer"),
        ({"ppo.net_arch": "64,x"}, r"ppo.net_arch='64,x' is not understood"),
        ({"ppo.net_arch": "1.5,2"}, r"ppo.net_arch='1.5,2' is not a tuple"),
        ({"lspi.observation_ranges": "(0, 1, 2),"}, "is not a tuple"),
        ({"random_search.batch": "0"}, "random_search.batch must be a positive integer"),
        ({"bo.rho": "inf"}, "bo.rho must be a positive finite number, got inf"),
        ({"bo.acq.cma_sigma0": "inf"}, "bo.acq.cma_sigma0 must be a positive finite number"),
        ({"bo.acq.cma_start": "centre"}, "bo.acq.cma_start='centre' is not allowed"),
    ],
)
def test_bad_settings_name_the_key(settings: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        apply_settings(PolicySearchConfig(), settings)


def test_optional_keys_take_none_or_their_type() -> None:
    config = apply_settings(PolicySearchConfig(), {"bo.acq.lbfgs_maxiter": "200"})
    assert config.bo.acq.lbfgs_maxiter == 200
    assert config_from_dict(PolicySearchConfig, config_to_dict(config)) == config
    config = apply_settings(config, {"bo.acq.lbfgs_maxiter": "None"})
    assert config.bo.acq.lbfgs_maxiter is None


def test_threshold_defaults_per_domain() -> None:
    assert math.isnan(PolicySearchConfig().threshold)
    assert PolicySearchConfig(env="cartpole").solved_return == 1000.0
    assert PolicySearchConfig(threshold=5.0).solved_return == 5.0


def test_config_survives_a_json_round_trip_with_tuple_fields() -> None:
    """Manifests store configs as JSON, which turns tuples (PPO's net_arch) into lists."""
    import dataclasses
    import json
    import math

    from bayesrl.experiments.base import config_from_dict, config_to_dict
    from bayesrl.experiments.registry import get_experiment

    experiment = get_experiment("policy-search")
    config = experiment.default_config()
    again = config_from_dict(experiment.config_cls, json.loads(json.dumps(config_to_dict(config))))
    assert math.isnan(config.threshold) and math.isnan(again.threshold)  # JSON: NaN -> null
    assert dataclasses.replace(again, threshold=0.0) == dataclasses.replace(config, threshold=0.0)
    assert again.ppo.net_arch == (64, 64)


def test_every_key_show_lists_can_be_set_to_its_printed_default() -> None:
    """``bayesrl show`` listed ppo.net_arch and lspi.rbf_grid, which --set refused."""
    from bayesrl.experiments import registry
    from bayesrl.utils import dumps_json

    for experiment in registry.experiments().values():
        default = experiment.default_config()
        for key in config_keys(experiment.config_cls):
            if isinstance(key.default, float) and math.isnan(key.default):
                text = "nan"
            elif isinstance(key.default, bool):
                text = str(key.default).lower()
            else:
                text = str(key.default)
            config = apply_settings(default, {key.name: text})
            assert dumps_json(config_to_dict(config)) == dumps_json(config_to_dict(default)), (
                key.name
            )


@pytest.mark.parametrize(
    ("settings", "expected"),
    [
        ({"ppo.net_arch": "32,16"}, ("ppo", "net_arch", (32, 16))),
        ({"ppo.net_arch": "(8,)"}, ("ppo", "net_arch", (8,))),
        ({"ppo.net_arch": "8"}, ("ppo", "net_arch", (8,))),
        ({"lspi.rbf_grid": "5"}, ("lspi", "rbf_grid", 5)),
        ({"lspi.rbf_grid": "3,3,5,5"}, ("lspi", "rbf_grid", (3, 3, 5, 5))),
        ({"lspi.box_actions": "-1, 1"}, ("lspi", "box_actions", (-1.0, 1.0))),
        (
            {"lspi.observation_ranges": "(-1, 1), (0, 2.5)"},
            ("lspi", "observation_ranges", ((-1.0, 1.0), (0.0, 2.5))),
        ),
        ({"lspi.observation_ranges": "none"}, ("lspi", "observation_ranges", None)),
        ({"threshold": "inf"}, ("", "threshold", math.inf)),
    ],
)
def test_tuple_keys_are_set_in_literal_syntax(settings: dict, expected: tuple) -> None:
    group, name, value = expected
    config = apply_settings(PolicySearchConfig(), settings)
    assert getattr(getattr(config, group) if group else config, name) == value
    assert config_from_dict(PolicySearchConfig, config_to_dict(config)) == config


def test_non_finite_floats_survive_the_stored_json() -> None:
    from bayesrl.utils import decode_json, dumps_json

    config = apply_settings(PolicySearchConfig(), {"threshold": "-inf"})
    stored = json.loads(dumps_json(config_to_dict(config)))
    assert stored["threshold"] == "-inf" and stored["env"] == "cartpole"
    assert config_from_dict(PolicySearchConfig, stored).threshold == -math.inf
    assert decode_json(stored)["threshold"] == -math.inf
