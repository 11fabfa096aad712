"""``umibridge publish <path> --repo-id ORG/NAME [--dry-run]``: push a finalized dataset or feature cache.

Only publishable folders go up (docs/engineering.md, "Publishing"):

* a LeRobot dataset (``meta/info.json``) that passes :func:`umibridge.converters.validate.validate_dataset`
  and carries its card (``README.md``, rendered by the converter); or
* a feature cache: a folder holding ``feature_store.json`` (written by ``umibridge features``).

The upload is ``huggingface_hub.HfApi.upload_large_folder`` (resumable, multi-worker). The
token comes from the environment only (``HF_TOKEN``); it never enters a config, a log or the
plan. ``--dry-run`` prints the exact plan as JSON (files, sizes, card) and touches nothing.

``run(PublishConfig(...)) -> plan`` is the stage; :mod:`umibridge.publish.cli` its command line.
"""

from umibridge.publish.config_publish import PublishConfig
from umibridge.publish.hub import IGNORE_PATTERNS, LEROBOT_TAG, NotPublishable, plan, run, upload

__all__ = ["IGNORE_PATTERNS", "LEROBOT_TAG", "NotPublishable", "PublishConfig", "plan", "run", "upload"]
