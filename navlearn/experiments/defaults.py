"""What the experiments default to when a caller does not say: the paper's sequence of
worlds, the noise of a sweep's learner, and the adaptation's configurations as
``navlearn adapt`` builds them.
"""

from __future__ import annotations

from dataclasses import replace

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.runfile import preset
from navlearn.learn.learner import LearnConfig
from navlearn.sim.noise import DEFAULT as DEFAULT_NOISE

WORLDS = ("E1", "E2", "E3", "E4", "E5")


def with_sweep_noise(learn_config: LearnConfig) -> LearnConfig:
    """A sweep says its noise: ``learn_config`` with the default noise unless it gives one
    (``noise=None`` would mean each world's own)."""
    if learn_config.noise is None:
        return replace(learn_config, noise=DEFAULT_NOISE)
    return learn_config


def adapt_configs(
    config: AdaptConfig | None, learn_config: LearnConfig | None
) -> tuple[AdaptConfig, LearnConfig]:
    """The adaptation and learning configurations, defaulted as ``navlearn adapt`` does
    (the ``paper`` preset; learning evaluates on as many trials as adaptation)."""
    config = config or preset("paper")
    eval_trials = config.evaluation.trials
    return config, with_sweep_noise(learn_config or LearnConfig(eval_trials=eval_trials))
