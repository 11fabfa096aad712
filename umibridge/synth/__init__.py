"""The embedded synthetic world: a procedural OpenCV tabletop written in the real raw formats.

``run(SynthConfig(out, scale, seed))`` writes EgoDex, HiFi-UMI and Marvin teleop trees plus a
ground-truth sidecar (docs/formats/raw_layouts.md) that :func:`read_ground_truth` reads back;
:class:`~umibridge.synth.render.RobotSceneRenderer` has the robot views the deploy simulator shows.
"""

from umibridge.synth.config_synth import PRESETS, SynthConfig
from umibridge.synth.ground_truth import GroundTruth, GroundTruthError, read_ground_truth
from umibridge.synth.world import CONTACT_SHEET, SynthError, run

__all__ = ["CONTACT_SHEET", "PRESETS", "GroundTruth", "GroundTruthError", "SynthConfig", "SynthError",
           "read_ground_truth", "run"]
