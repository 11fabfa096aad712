"""The Stage 2 artifact: a plain LeRobot policy folder (no query head, no teacher).

The query head and the teacher live outside the policy's module tree during training, so the
policy's own ``save_pretrained`` already writes exactly the stock state dict; the folder also gets
LeRobot's pre/post-processors so ``make_pre_post_processors(cfg, pretrained_path=DIR)`` works.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from umibridge.io import PartialPath


class ExportError(RuntimeError):
    """The policy folder would not be a stock LeRobot policy (foreign parameters in its state dict)."""


def save_policy_folder(policy: nn.Module, folder: str | Path, preprocessor: Any = None, postprocessor: Any = None,
                       forbidden_prefixes: tuple[str, ...] = ("head.", "regularizer.", "teacher.")) -> Path:
    """Write ``policy`` (+ processors) to ``folder`` atomically (built under ``.partial``, then renamed).

    Args:
        policy: a LeRobot ``PreTrainedPolicy``.
        folder: destination; replaced whole if it exists.
        preprocessor: LeRobot pre-processor pipeline to save alongside (optional).
        postprocessor: LeRobot post-processor pipeline (optional).
        forbidden_prefixes: state-dict key prefixes that must not be in a deployable policy.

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
        partial.commit()
    except BaseException:
        partial.discard()
        raise
    return Path(folder)
