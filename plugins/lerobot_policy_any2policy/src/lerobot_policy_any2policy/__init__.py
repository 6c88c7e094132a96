"""LeRobot plugin for the Any2Policy policy: `lerobot-train --policy.type=any2policy`.

lerobot 0.6 imports every installed distribution named `lerobot_policy_*` at start-up
(`register_third_party_plugins`); importing the configuration registers the `any2policy` type, and the
factory finds `modeling_any2policy.Any2PolicyPolicy` and `processor_any2policy.
make_any2policy_pre_post_processors` by naming convention. The model itself is
`any2policy.policy.Any2Policy`; this package only adapts lerobot batches to it.
"""

from lerobot_policy_any2policy.configuration_any2policy import Any2PolicyConfig

__all__ = ["Any2PolicyConfig"]
