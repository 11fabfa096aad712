"""A LeRobot policy plugin: SmolVLA whose training ``forward`` adds the Stage 2 regularizer.

Stock ``lerobot-train --policy.type=umibridge_smolvla`` finds it through the installed distribution
``lerobot_policy_umibridge`` (``plugins/lerobot_policy_umibridge``, installed by ``make setup``: LeRobot imports
every installed ``lerobot_policy_*`` distribution before parsing), or, without that distribution, with
``--policy.discover_packages_path=umibridge.policy.lerobot_plugin``. Each checkpoint's ``pretrained_model`` gets a
stock SmolVLA twin, ``pretrained_model_smolvla`` (:func:`export_stock_smolvla`; also
``python -m umibridge.policy.export SRC [DST]``). docs/policy.md has the details.
"""

from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig
from umibridge.policy.lerobot_plugin.modeling_umibridge_smolvla import UmibridgeSmolVLAPolicy, export_stock_smolvla

__all__ = ["UmibridgeSmolVLAConfig", "UmibridgeSmolVLAPolicy", "export_stock_smolvla"]
