"""Camera frames of the simulated Marvin, from the synthetic world's robot renderer.

:class:`SimCameras` wraps ``umibridge.synth.render.RobotSceneRenderer`` (TCP poses in the
body frame + gripper openings -> ``{"head", "left_wrist", "right_wrist"}`` (H, W, 3) uint8), so
the simulated robot sees the same tabletop scenes the synthetic datasets were rendered from.
"""

from __future__ import annotations

import numpy as np


class SimCameras:
    """The three robot views of one synthetic scene.

    Args:
        task, scene, seed: which synthetic scene (``umibridge.synth.tasks.TASKS``).
        size: square image size (the paper's 224).
    """

    def __init__(self, task: str, scene: str, seed: int, size: int) -> None:
        from umibridge.synth.render import RobotSceneRenderer

        self.renderer = RobotSceneRenderer(task=task, scene=scene, seed=seed, size=size)

    def render(self, tcp: dict[str, np.ndarray], gripper: dict[str, float], t: float) -> dict[str, np.ndarray]:
        """Views at TCP poses (body frame, metres), gripper openings (metres), scene time ``t`` (s)."""
        return self.renderer.render(tcp, gripper, t=t)
