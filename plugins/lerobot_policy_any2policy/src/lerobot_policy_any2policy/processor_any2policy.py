"""Pre/post-processing for the Any2Policy lerobot plugin: lerobot's default pipeline.

Rename -> batch -> device -> normalise (state, action by MEAN_STD from the dataset stats; images left
as they are for the frozen encoder), and unnormalise -> CPU on the way out.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_policy_any2policy.configuration_any2policy import Any2PolicyConfig


def make_any2policy_pre_post_processors(
    config: Any2PolicyConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
