"""jpg.configs: the stages' configurations, and the names they share with the implementations."""

import numpy as np
import pytest

from jpg import calibration, configs, losses
from jpg.config import ConfigError, from_dict


def test_every_loss_and_calibration_the_configs_name_is_implemented():
    logits, labels = np.array([0.5, -1.0, 2.0], np.float32), np.array([1.0, 0.0, 1.0], np.float32)
    for name in configs.LOSSES:  # each name builds a loss that returns one value per example
        assert np.asarray(losses.make_loss(name)(logits, labels)).shape in ((3,), ())
    with pytest.raises(ValueError, match="unknown loss"):
        losses.make_loss("hinge")
    for name in configs.CALIBRATIONS:
        fitted = calibration.fit(name, np.linspace(-2, 2, 40), np.arange(40) % 3 == 0)
        assert fitted["method"] == name


def test_the_stage_configs_check_their_values_and_the_rules_across_keys():
    assert from_dict(configs.GSPConfig, {"loss": "bce"}).loss == "bce"
    with pytest.raises(ConfigError, match="loss"):
        from_dict(configs.GSPConfig, {"loss": "hinge"})
    with pytest.raises(ConfigError, match="'address' is for executor = 'ray'"):
        from_dict(configs.RunConfig, {"address": "auto"})
    with pytest.raises(ConfigError, match="cannot exceed agent.buffer_size"):
        from_dict(configs.SACStageConfig, {"agent": {"batch_size": 512, "buffer_size": 256}})
    with pytest.raises(ConfigError, match="not used by reward = 'gsp'"):
        from_dict(configs.SACStageConfig, {"grasp_reward": 2.0})
    with pytest.raises(ConfigError, match="heuristic_share"):  # a removed option, used, is refused
        from_dict(configs.SACStageConfig, {"heuristic_share": 0.3})
