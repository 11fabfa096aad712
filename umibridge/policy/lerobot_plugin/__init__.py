"""A LeRobot policy plugin: SmolVLA whose training ``forward`` adds the Stage 2 regularizer.

Stock ``lerobot-train`` finds it with ``--policy.discover_packages_path=umibridge.policy.lerobot_plugin``
(LeRobot imports the package before parsing), then ``--policy.type=umibridge_smolvla``. Its
checkpoints carry the query head; :func:`export_stock_smolvla` turns one into a plain SmolVLA folder.
"""

from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig
from umibridge.policy.lerobot_plugin.modeling_umibridge_smolvla import UmibridgeSmolVLAPolicy, export_stock_smolvla

__all__ = ["UmibridgeSmolVLAConfig", "UmibridgeSmolVLAPolicy", "export_stock_smolvla"]
