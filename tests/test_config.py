"""Configs: every bundled one loads, and command-line overrides change one value or fail with a clear message."""

import pytest

from reco.model.config import bundled_configs, load_config, override_config


def test_every_bundled_config_loads():
    names = bundled_configs()
    assert {"tiny", "cpu-default", "cpu-pretrain", "cpu-refine", "paper-r50"} <= set(names)
    for name in names:
        assert load_config(name).name == name


def test_overrides_set_nested_values_with_toml_syntax():
    cfg = override_config(load_config("tiny"), ["train.lambda_offset=0", "train.given=independent",
                                                "model.image_size=[96, 64]", "train.perturb.sigma={ yaw = 2.0 }"])
    assert cfg.train.lambda_offset == 0
    assert cfg.train.given == "independent"
    assert cfg.model.image_size == (96, 64)
    assert cfg.train.perturb.sigma == {"yaw": 2.0}
    assert load_config("tiny").train.lambda_offset != 0  # the bundled config itself is untouched


@pytest.mark.parametrize("assignment, message", [
    ("train.nope=1", "unknown key 'train.nope'"),
    ("steps", "expected KEY=VALUE"),
    ("train.steps.x=1", "'steps' is not a config section"),
    ("model.variant=sideways", "model.variant must be one of"),
])
def test_bad_overrides_fail_with_a_message_naming_them(assignment, message):
    with pytest.raises(ValueError, match=message):
        override_config(load_config("tiny"), [assignment])
