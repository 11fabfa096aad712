"""Scenes: table look, lighting-free colours, and the action-irrelevant distractors.

A scene is fixed per ``scene`` id (table colours, distractor parameters); the objects of a take
come from :func:`umibridge.synth.tasks.sample_layout`. Distractors move on their own clock
(episode seconds), independent of the task, so a latent that encodes them encodes nothing the
arms did: a bouncing ball, a rotating fan disc and a flickering screen.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

TABLE_X = (-0.30, 0.38)
TABLE_Y = (-0.48, 0.48)
DISTRACTOR_NAMES = ("ball", "fan_blade_tip", "screen")

_TABLE_PALETTES = [
    ((0.80, 0.68, 0.52), (0.66, 0.53, 0.38)),
    ((0.78, 0.78, 0.74), (0.58, 0.60, 0.58)),
    ((0.70, 0.58, 0.48), (0.52, 0.40, 0.32)),
    ((0.74, 0.80, 0.72), (0.55, 0.64, 0.55)),
]
_SCREEN_COLORS = np.array([[0.1, 0.9, 0.9], [0.95, 0.2, 0.7], [0.95, 0.9, 0.15], [0.2, 0.3, 0.95], [0.9, 0.9, 0.9]])


@dataclass(frozen=True)
class SceneStyle:
    """Everything about a scene that is not the task's objects."""

    scene: str
    table_light: tuple[float, float, float]
    table_dark: tuple[float, float, float]
    floor: tuple[float, float, float]
    background: tuple[float, float, float]
    ball_x: float
    ball_speed: float
    ball_phase: float
    ball_bounce_hz: float
    fan_y: float
    fan_omega: float
    screen_y: float
    screen_period: float
    screen_seed: int

    @staticmethod
    def sample(scene: str, rng: np.random.Generator) -> SceneStyle:
        """A random scene; distractors on the far side of the table, fan and screen on opposite sides."""
        light, dark = _TABLE_PALETTES[int(rng.integers(len(_TABLE_PALETTES)))]
        floor = tuple(rng.uniform(0.3, 0.45, 3))
        background = tuple(np.full(3, rng.uniform(0.72, 0.9)) + rng.uniform(-0.03, 0.03, 3))  # near-grey walls
        side = 1.0 if rng.random() < 0.5 else -1.0
        return SceneStyle(
            scene, light, dark, floor, background,
            float(rng.uniform(0.25, 0.31)), float(rng.uniform(0.15, 0.35)), float(rng.uniform(0, 1)),
            float(rng.uniform(0.8, 1.6)), float(side * 0.36), float(rng.uniform(2.0, 6.0) * rng.choice([-1, 1])),
            float(-side * 0.34), float(rng.uniform(0.25, 0.6)), int(rng.integers(1 << 30)),
        )

    def with_motion(self, speed: float) -> SceneStyle:
        """The same scene with its distractors ``speed`` times as fast (ball, fan, screen changes); 1: itself."""
        if speed == 1.0:
            return self
        return replace(self, ball_speed=self.ball_speed * speed, ball_bounce_hz=self.ball_bounce_hz * speed,
                       fan_omega=self.fan_omega * speed, screen_period=self.screen_period / speed)

    def relit(self, gain: float, tint: np.ndarray, wall_shift: np.ndarray) -> SceneStyle:
        """The same scene under other light: table and floor colours times ``gain * tint`` (3,), the wall shifted.

        The objects, arms and distractors keep their colours (they are not part of the style's palette).
        """
        def lit(c):
            return tuple(float(v) for v in np.clip(np.asarray(c) * gain * np.asarray(tint), 0.0, 1.0))

        wall = tuple(float(v) for v in np.clip(np.asarray(self.background) + np.asarray(wall_shift), 0.0, 1.0))
        return replace(self, table_light=lit(self.table_light), table_dark=lit(self.table_dark),
                       floor=lit(self.floor), background=wall)

    # ------------------------------------------------------------------ distractor states
    def ball(self, t: np.ndarray) -> np.ndarray:
        """Ball centre (N,3): slides along y between the table edges (reflecting), bouncing in z."""
        t = np.asarray(t, float)
        span = 0.7
        s = (self.ball_phase * 2 * span + self.ball_speed * t) % (2 * span)
        y = -span / 2 + np.where(s < span, s, 2 * span - s)
        z = 0.022 + 0.05 * np.abs(np.sin(np.pi * self.ball_bounce_hz * t))
        return np.stack([np.full_like(t, self.ball_x), y, z], -1)

    def fan_angle(self, t: np.ndarray) -> np.ndarray:
        """Fan rotor angle (rad) at episode times ``t``."""
        return self.fan_omega * np.asarray(t, float)

    def fan_centre(self) -> np.ndarray:
        """Fan hub position."""
        return np.array([0.34, self.fan_y, 0.13])

    def fan_tip(self, t: np.ndarray) -> np.ndarray:
        """Tip of blade 0 (N,3); the fan disc faces the operator (its axis is the table x)."""
        a = self.fan_angle(t)
        c = self.fan_centre()
        return np.stack([np.full_like(a, c[0]), c[1] + 0.075 * np.cos(a), c[2] + 0.075 * np.sin(a)], -1)

    def screen_centre(self) -> np.ndarray:
        """Screen panel centre."""
        return np.array([0.36, self.screen_y, 0.11])

    def screen_rgb(self, t: np.ndarray) -> np.ndarray:
        """Screen colour (N,3) in [0,1]: a new random colour every ``screen_period`` s, flickering at 7 Hz."""
        t = np.asarray(t, float)
        slot = np.floor(t / self.screen_period).astype(np.int64)
        idx = (slot * 2654435761 + self.screen_seed) % len(_SCREEN_COLORS)
        flicker = 0.75 + 0.25 * np.sign(np.sin(2 * np.pi * 7.0 * t + self.screen_seed))
        return _SCREEN_COLORS[idx] * flicker[:, None] if t.ndim else _SCREEN_COLORS[idx] * flicker

    def tracks(self, t: np.ndarray) -> np.ndarray:
        """Distractor positions (N,3,3) in the table frame, in :data:`DISTRACTOR_NAMES` order."""
        t = np.atleast_1d(np.asarray(t, float))
        return np.stack([self.ball(t), self.fan_tip(t), np.broadcast_to(self.screen_centre(), (len(t), 3))], 1)
