"""Config: defaults from the paper, validation naming the field, JSON round-trip, CLI."""

import dataclasses

import pytest

from dexjax.config import Config, from_cli


def test_paper_defaults():
    c = Config()
    # Table 1 (SAC), Table 2 (dynamics), Table 3 (planner), Section 2.3 (costs).
    assert (c.sac.learning_rate, c.sac.hidden_sizes, c.sac.discount, c.sac.batch_size) == (
        3e-4, (256, 256), 0.99, 256)
    assert (c.dynamics.learning_rate, c.dynamics.hidden_size, c.dynamics.num_polar_layers,
            c.dynamics.chi, c.dynamics.weight_decay, c.dynamics.ensemble_size) == (
        1e-4, 256, 2, 0.4, 1e-4, 3)
    assert (c.planner.mu0, c.planner.mu_max, c.planner.delta0, c.planner.delta_star,
            c.planner.max_iterations, c.planner.horizon, c.planner.alpha_decay) == (
        0.1, 10.0, 1.5, 1.2, 20, 15, 1.1)
    assert (c.env.alpha_s, c.env.alpha_a, c.env.ctrl_dt, c.env.episode_length) == (
        0.2, 0.3, 0.02, 500)
    assert c.validate() is c


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().env.task = "pointer"  # type: ignore[misc]


@pytest.mark.parametrize("override, field", [
    ({"sac.learning_rate": -1e-3}, "sac.learning_rate"),
    ({"sac.learning_rate": 0.0}, "sac.learning_rate"),
    ({"dynamics.learning_rate": 0.0}, "dynamics.learning_rate"),
    ({"planner.horizon": 0}, "planner.horizon"),
    ({"planner.scan_unroll": 0}, "planner.scan_unroll"),
    ({"planner.jacobian": "central"}, "planner.jacobian"),
    ({"planner.jacobian_precision": "fp16"}, "planner.jacobian_precision"),
    ({"planner.riccati_precision": "fp16"}, "planner.riccati_precision"),
    ({"planner.line_search_chunk": -2}, "planner.line_search_chunk"),
    ({"planner.line_search_chunk": 2.5}, "planner.line_search_chunk"),
    ({"planner.max_retries": -2}, "planner.max_retries"),
    ({"planner.max_retries": 1.5}, "planner.max_retries"),
    ({"planner.max_retries": True}, "planner.max_retries"),
    ({"replay.hvat_fraction": 1.5}, "replay.hvat_fraction"),
    ({"replay.hvat_fraction": -0.1}, "replay.hvat_fraction"),
    ({"env.task": "juggle"}, "env.task"),
    ({"replay.capacity": 10}, "replay.capacity"),
    ({"train.num_envs": 0}, "train.num_envs"),
    ({"train.num_envs": 2.5}, "train.num_envs"),
    ({"sac.batch_size": "256"}, "sac.batch_size"),
    ({"train.hvat": 1}, "train.hvat"),
    ({"dynamics.chi": 2.0}, "dynamics.chi"),
    ({"planner.mu_max": 0.01}, "planner.mu_max"),
    ({"sac.discount": 1.0}, "sac.discount"),
    ({"dynamics.ensemble_size": 1}, "dynamics.ensemble_size"),
    ({"train.hvat_dynamics": "oracle"}, "train.hvat_dynamics"),
    ({"train.hvat_dynamics": "true", "env.impl": "warp"}, "train.hvat_dynamics"),
    ({"train.hvat_diagnostics": True, "env.impl": "warp"}, "train.hvat_diagnostics"),
    ({"train.hvat_start_steps": -1}, "train.hvat_start_steps"),
    ({"train.hvat_start_steps": 32_000}, "train.hvat_start_steps"),  # = total_env_steps
])
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        Config().replace(**override).validate()


def test_unknown_field_rejected():
    with pytest.raises(ValueError, match="unknown config field"):
        Config().replace(**{"sac.learning_rat": 1e-3})
    with pytest.raises(ValueError, match="unknown config field"):
        Config.from_dict({"env": {"tsk": "reach"}})


def test_json_round_trip():
    c = Config().replace(**{"env.task": "pointer", "sac.hidden_sizes": (32, 16),
                            "train.num_seeds": 3})
    assert Config.from_json(c.to_json()) == c


def test_cli_overrides():
    c = from_cli(["--env.task", "pointer", "--train.num-envs", "8", "--train.hvat", "False"])
    assert (c.env.task, c.train.num_envs, c.train.hvat) == ("pointer", 8, False)
    with pytest.raises(ValueError, match="planner.horizon"):
        from_cli(["--planner.horizon", "0"])
