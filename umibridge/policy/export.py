"""The Stage 2 artifact: a plain LeRobot policy folder (no query head, no teacher).

The query head and the teacher live outside the policy's module tree during training, so the
policy's own ``save_pretrained`` already writes exactly the stock state dict; the folder also gets
LeRobot's pre/post-processors so ``make_pre_post_processors(cfg, pretrained_path=DIR)`` works.

:func:`export_stock_smolvla` does the same for a checkpoint of the ``umibridge_smolvla`` LeRobot plugin
(``lerobot-train`` writes it beside each checkpoint; ``python -m umibridge.policy.export SRC [DST]`` by hand).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from torch import nn

from umibridge.io import PartialPath
from umibridge.schema import POLICY_META_FILE


class ExportError(RuntimeError):
    """The policy folder would not be a stock LeRobot policy (foreign parameters in its state dict)."""


def save_policy_folder(policy: nn.Module, folder: str | Path, preprocessor: Any = None, postprocessor: Any = None,
                       forbidden_prefixes: tuple[str, ...] = ("head.", "regularizer.", "teacher."),
                       state: str = "relative") -> Path:
    """Write ``policy`` (+ processors) to ``folder`` atomically (built under ``.partial``, then renamed).

    Args:
        policy: a LeRobot ``PreTrainedPolicy``.
        folder: destination; replaced whole if it exists.
        preprocessor: LeRobot pre-processor pipeline to save alongside (optional).
        postprocessor: LeRobot post-processor pipeline (optional).
        forbidden_prefixes: state-dict key prefixes that must not be in a deployable policy.
        state: the ``observation.state`` convention it was trained on; ``absolute`` is recorded in
            :data:`~umibridge.schema.POLICY_META_FILE` (a ``relative`` folder stays exactly what LeRobot writes).

    Raises:
        ExportError: a parameter of the regularizer or teacher leaked into the policy.
    """
    leaked = [k for k in policy.state_dict() if k.startswith(forbidden_prefixes)]
    if leaked:
        raise ExportError(f"training-only parameters in the policy state dict: {leaked[:5]}")
    partial = PartialPath(folder)
    try:
        policy.save_pretrained(partial.tmp)
        for pipeline in (preprocessor, postprocessor):
            if pipeline is not None:
                pipeline.save_pretrained(partial.tmp)
        if state != "relative":
            (Path(partial.tmp) / POLICY_META_FILE).write_text(json.dumps({"state": state}) + "\n", encoding="utf-8")
        partial.commit()
    except BaseException:
        partial.discard()
        raise
    return Path(folder)


TRAINING_ONLY_PREFIXES = ("regularizer.", "reg_step")
"""State-dict keys of the ``umibridge_smolvla`` plugin that a stock SmolVLA does not have (the query head, the λ
schedule's update counter)."""

NOT_EXPORTED = frozenset({"config.json", "model.safetensors", "train_config.json", "adapter_config.json",
                          "adapter_model.safetensors"})
"""Files of a plugin folder that the export rewrites or leaves out (``train_config.json`` names the plugin type)."""

STOCK_EXPORT_SUFFIX = "_smolvla"
"""``lerobot-train`` of the plugin writes ``<step>/pretrained_model_smolvla`` beside ``<step>/pretrained_model``."""


def export_stock_smolvla(src: str | Path, dst: str | Path) -> Path:
    """A plain SmolVLA folder from a ``umibridge_smolvla`` checkpoint folder (head, counter, extra fields dropped).

    Needs only LeRobot (not the plugin), so it also runs where umibridge is not importable as a plugin.

    Args:
        src: a ``lerobot-train`` ``.../checkpoints/<step>/pretrained_model`` folder (``config.json`` of type
            ``umibridge_smolvla`` + ``model.safetensors`` + the processors).
        dst: destination folder (built under ``.partial``, then renamed; replaced whole if it exists).

    Raises:
        ExportError: ``src`` is not a ``umibridge_smolvla`` or ``smolvla`` policy folder.
    """
    import dataclasses
    import shutil

    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from safetensors.torch import load_file, save_file

    from umibridge.io import atomic_write_json, read_json

    src = Path(src)
    if not (src / "config.json").is_file() or not (src / "model.safetensors").is_file():
        raise ExportError(f"{src}: not a policy folder (config.json and model.safetensors expected)")
    source = read_json(src / "config.json")
    if source.get("type") not in ("umibridge_smolvla", "smolvla"):
        raise ExportError(f"{src}: a {source.get('type')!r} policy, not umibridge_smolvla")
    keep = {f.name for f in dataclasses.fields(SmolVLAConfig)}
    config = {"type": "smolvla", **{k: v for k, v in source.items() if k in keep}}
    weights = {k: v for k, v in load_file(str(src / "model.safetensors")).items()
               if not k.startswith(TRAINING_ONLY_PREFIXES)}
    partial = PartialPath(dst)
    partial.tmp.mkdir(parents=True)
    try:
        save_file(weights, str(partial.tmp / "model.safetensors"))
        atomic_write_json(partial.tmp / "config.json", config)
        for f in src.iterdir():  # the processors and their artifacts (e.g. the saved tokenizer folder)
            if f.name in NOT_EXPORTED:
                continue
            if f.is_dir():
                shutil.copytree(f, partial.tmp / f.name)
            else:
                shutil.copy2(f, partial.tmp / f.name)
        partial.commit()
    except BaseException:
        partial.discard()
        raise
    return Path(dst)


def main(argv: list[str] | None = None) -> int:
    """``python -m umibridge.policy.export SRC [DST]``: :func:`export_stock_smolvla` (DST: ``SRC`` + ``_smolvla``)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m umibridge.policy.export",
                                     description="Write the stock SmolVLA folder of a umibridge_smolvla checkpoint.")
    parser.add_argument("src", type=Path, help=".../checkpoints/<step>/pretrained_model of a lerobot-train run")
    parser.add_argument("dst", type=Path, nargs="?", help=f"destination (default: SRC{STOCK_EXPORT_SUFFIX})")
    args = parser.parse_args(argv)
    dst = args.dst or args.src.with_name(args.src.name + STOCK_EXPORT_SUFFIX)
    try:
        print(export_stock_smolvla(args.src, dst))
    except ExportError as e:
        print(f"error: {e}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
