"""A recording fake of pymarvin's ``Marvin_Robot`` facade (the real controller is unreachable here)."""

from __future__ import annotations


class FakeMarvinController:
    """Same method names and return conventions as ``pymarvin.Marvin_Robot``; records every call."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.joints_deg = [[0.0, -30.0, 0.0, 60.0, 0.0, 0.0, 0.0], [1.0, -31.0, 2.0, 61.0, 3.0, 4.0, 5.0]]
        self.serial = 0
        self.err_code = 7  # starts in error, so connect() must clear it

    def connect(self, robot_ip: str):
        self.calls.append(("connect", robot_ip))
        return True

    def subscribe(self, dcss):
        self.calls.append(("subscribe",))
        self.serial += 1
        return {
            "states": [{"cur_state": 1, "cmd_state": 1, "err_code": self.err_code},
                       {"cur_state": 1, "cmd_state": 1, "err_code": 0}],
            "outputs": [{"frame_serial": self.serial, "fb_joint_pos": list(q)} for q in self.joints_deg],
        }

    def clear_set(self):
        self.calls.append(("clear_set",))

    def send_cmd(self):
        self.calls.append(("send_cmd",))

    def clear_error(self, arm: str):
        self.calls.append(("clear_error", arm))
        self.err_code = 0

    def set_state(self, arm: str, state: int):
        self.calls.append(("set_state", arm, state))

    def set_vel_acc(self, arm: str, velRatio: int, AccRatio: int):  # noqa: N803 (the SDK's names)
        self.calls.append(("set_vel_acc", arm, velRatio, AccRatio))

    def set_joint_cmd_pose(self, arm: str, joints: list):
        self.calls.append(("set_joint_cmd_pose", arm, list(joints)))

    def soft_stop(self, arm: str):
        self.calls.append(("soft_stop", arm))

    def release_robot(self):
        self.calls.append(("release_robot",))
