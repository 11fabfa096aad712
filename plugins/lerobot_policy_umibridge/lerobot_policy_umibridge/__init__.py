"""LeRobot third-party plugin: importing it registers ``--policy.type=umibridge_smolvla``.

``lerobot.utils.import_utils.register_third_party_plugins()`` (run by ``lerobot-train``, ``lerobot-record``,
``lerobot-rollout``, the policy server) imports every installed distribution whose name starts with
``lerobot_policy_``, by that name; the config's import runs ``PreTrainedConfig.register_subclass``. LeRobot then
finds the policy and processors beside the config class (``umibridge.policy.lerobot_plugin``).
"""

from umibridge.policy.lerobot_plugin import UmibridgeSmolVLAConfig, UmibridgeSmolVLAPolicy

__all__ = ["UmibridgeSmolVLAConfig", "UmibridgeSmolVLAPolicy"]
