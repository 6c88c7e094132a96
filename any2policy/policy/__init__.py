"""The Any2Policy policy: configuration, model, and the control API (`control.Any2PolicyAgent`)."""

from any2policy.policy.configuration_any2policy import INSTRUCTIONS, OBSERVATIONS, Any2PolicyConfig
from any2policy.policy.modeling_any2policy import Any2Policy, InstructionCache, TokenLearner

__all__ = ["INSTRUCTIONS", "OBSERVATIONS", "Any2Policy", "Any2PolicyConfig", "InstructionCache", "TokenLearner"]
