"""``<output_dir>/umibridge_metrics.jsonl``: the Stage 2 terms of every training forward of a ``lerobot-train`` run.

LeRobot 0.7's ``lerobot-train`` already prints the floats of the policy's ``output_dict`` in its console line
(averaged over ``--log_freq`` updates) and sends them to trackio; it writes no local metrics file, and the
policy is not told the run's folder. So rows (``step``, ``loss``, ``loss_R``, ``loss_align``,
``loss_policy_dyn``, ``lambda_align``, ``lambda_dyn``, ``active_arms``) are held in memory until the folder is
known and appended from then on. The folder is ``--output_dir`` when it is on the command line, else learnt at
the first checkpoint save (``<output_dir>/checkpoints/<step>/pretrained_model``, see the plugin's
postprocessor). After a ``--resume`` the steps after the last checkpoint appear twice: the last row of a step
is the one that counts. Only the main process writes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

METRICS_FILE = "umibridge_metrics.jsonl"
MAX_PENDING = 100_000
"""rows kept while the run folder is unknown (the oldest are dropped beyond it)."""


def _cli_output_dir() -> Path | None:
    """``--output_dir`` of this process's command line (``lerobot-train``'s), if given."""
    for i, arg in enumerate(sys.argv):
        if arg.startswith("--output_dir="):
            return Path(arg.split("=", 1)[1])
        if arg == "--output_dir" and i + 1 < len(sys.argv):
            return Path(sys.argv[i + 1])
    return None


class MetricsLog:
    """Appends one JSON row per training forward to ``<run>/umibridge_metrics.jsonl`` once ``run`` is known."""

    def __init__(self) -> None:
        self.run: Path | None = None
        self.pending: list[dict[str, Any]] = []
        self._looked_at_argv = False

    @property
    def path(self) -> Path | None:
        """The metrics file (None until the run folder is known)."""
        return None if self.run is None else self.run / METRICS_FILE

    def set_run(self, run: str | Path) -> None:
        """The run's output folder; flushes the rows held so far."""
        self.run = Path(run)
        self.flush()

    def record(self, step: int, metrics: dict[str, Any]) -> None:
        """One row: the update number (1-based, as lerobot-train's ``step``) and the float metrics."""
        from lerobot.distributed import is_main_process

        if not is_main_process():
            return
        if self.run is None and not self._looked_at_argv:
            self._looked_at_argv = True
            cli = _cli_output_dir()
            if cli is not None:
                self.run = cli
        self.pending.append({"step": int(step), **{k: float(v) for k, v in metrics.items()
                                                   if isinstance(v, int | float) and not isinstance(v, bool)}})
        del self.pending[:-MAX_PENDING]
        self.flush()

    def flush(self) -> None:
        """Append the held rows (a no-op until the run folder is known)."""
        if self.run is None or not self.pending:
            return
        self.run.mkdir(parents=True, exist_ok=True)
        with open(self.run / METRICS_FILE, "a", encoding="utf-8") as f:
            f.writelines(json.dumps(row, sort_keys=True) + "\n" for row in self.pending)
        self.pending.clear()


METRICS = MetricsLog()
"""The process's log (one ``lerobot-train`` run per process)."""
