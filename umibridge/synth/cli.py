"""``umibridge synth``: write the synthetic world (EgoDex, HiFi-UMI, Marvin) and its ground truth."""

from __future__ import annotations

import sys

from umibridge.config import parse_config
from umibridge.synth.config_synth import SynthConfig
from umibridge.synth.world import SynthError, run


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`SynthConfig` and :func:`run` it; exit 2 on bad input."""
    cfg = parse_config(SynthConfig, list(sys.argv[1:] if argv is None else argv), prog="umibridge synth")
    try:
        figures = run(cfg)
    except SynthError as e:
        print(f"umibridge synth: {e}", file=sys.stderr)
        return 2
    counts = ", ".join(f"{s}: {v['episodes']} episodes / {v['frames']} frames" for s, v in figures["sources"].items())
    verb = "kept the unchanged world at" if figures.get("unchanged") else "wrote"
    print(f"umibridge synth: {verb} {cfg.out} ({counts}) in {figures['seconds']:.1f} s, "
          f"{figures['frames_per_s']:.0f} frames/s rendered on {figures['workers']} workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
