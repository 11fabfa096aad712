"""umibridge: action-anchored latents from human manipulation data, end to end.

The package is organised by pipeline stage (see README.md, "Layout"):
``geometry`` (pose mathematics shared by every stage), ``schema`` (the common feature
schema of the converted datasets), ``synth`` (the embedded synthetic world), and one
sub-package per later stage.
"""

__version__ = "0.1.0"
