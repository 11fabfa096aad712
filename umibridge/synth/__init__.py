"""The embedded synthetic world: a procedural OpenCV tabletop written in the real raw formats.

``generate(out, scale, seed)`` writes EgoDex, HiFi-UMI and Marvin teleop trees plus a
ground-truth sidecar (docs/formats/raw_layouts.md); :mod:`umibridge.synth.render` has the
robot-view renderer the deploy simulator uses.
"""

from umibridge.synth.world import SynthError, generate

__all__ = ["SynthError", "generate"]
