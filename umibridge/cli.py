"""The ``umibridge`` console entry point: one subcommand per pipeline stage.

Each subcommand lives in its stage's module as ``main(argv) -> int`` and parses a typed
draccus config (``--help`` lists every field). Modules are imported lazily so that
``umibridge --help`` and light stages never pay for torch / lerobot imports.
"""

from __future__ import annotations

import importlib
import os
import sys

from umibridge.config import DEBUG_ENV, InputError, debug_enabled, one_line
from umibridge.executors import OutputLocked, WorkerDied

# name -> (module, one-line help). Order is the order of the pipeline.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("umibridge.synth.cli", "generate the synthetic world in the real raw formats"),
    "convert": ("umibridge.converters.cli", "convert EgoDex / HiFi-UMI / Marvin raw data to LeRobot v3"),
    "validate": ("umibridge.converters.validate", "check a LeRobot dataset's integrity"),
    "features": ("umibridge.features.cli", "extract and cache frozen DINOv2 features"),
    "encoder": ("umibridge.features.dino_pretrain", "DINO self-supervised pretraining of a small frame encoder"),
    "pair": ("umibridge.pairing.cli", "pair ego and UMI episodes by DTW in feature space"),
    "filter": ("umibridge.filtering.cli", "per-arm activity filter (idle arm masks)"),
    "train-lam": ("umibridge.lam.cli", "Stage 1: train the action-anchored LAM"),
    "eval-lam": ("umibridge.lam.cli_eval", "Stage 1: evaluate a LAM (Table II metrics)"),
    "study": ("umibridge.study", "run a named study end to end (stage1-ablation, stage2)"),
    "train-policy": ("umibridge.policy.cli", "Stage 2: LAM-regularised VLA post-training"),
    "deploy": ("umibridge.deploy.cli", "run a policy in closed loop on the Marvin (or its simulator)"),
    "evaluate-policy": ("umibridge.deploy.evaluate", "task success of a policy over rollouts in the simulator"),
    "publish": ("umibridge.publish.cli", "publish a finalized dataset or feature cache to a hub"),
    "demo": ("umibridge.demo", "run the whole pipeline on the synthetic world"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items())
    return (f"usage: umibridge [--debug] <command> [options]\n\ncommands:\n{rows}\n\n"
            "`umibridge <command> --help` for options; `--debug` shows the traceback of an input error.")


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``umibridge [--debug] <command> ...`` to the stage's ``main``.

    An :class:`~umibridge.config.InputError` (bad value, path or file) prints one line and returns 2;
    ``--debug`` (or ``UMIBRIDGE_DEBUG=1``) lets it propagate with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--debug":
        os.environ[DEBUG_ENV] = "1"
        argv = argv[1:]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        import difflib

        hint = difflib.get_close_matches(name, COMMANDS, n=1)
        suggestion = f"; did you mean {hint[0]!r}?" if hint else ""
        print(f"umibridge: unknown command {name!r}{suggestion}", file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    module_name, _ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(f"umibridge {name}: this stage is not implemented yet ({module_name})", file=sys.stderr)
            return 3
        raise
    try:
        return int(module.main(rest) or 0)
    except InputError as e:
        if debug_enabled():
            raise
        print(f"umibridge {name}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except (WorkerDied, OutputLocked) as e:  # a killed worker (the rerun resumes), or another run on this --out
        if debug_enabled():
            raise
        print(f"umibridge {name}: error: {one_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
