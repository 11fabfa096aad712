"""LeRobot third-party plugin: importing it registers ``--robot.type=marvin``.

``lerobot.utils.import_utils.register_third_party_plugins()`` imports every installed
distribution named ``lerobot_robot_*``; the config's import runs ``RobotConfig.register_subclass``.
"""

from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
from umibridge.robots.marvin.marvin import MarvinRobot

__all__ = ["MarvinRobot", "MarvinRobotConfig"]
