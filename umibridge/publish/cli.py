"""``umibridge publish <path> --repo-id ORG/NAME [--dry-run]``: the plan as JSON, or the upload's summary."""

from __future__ import annotations

import json
import sys

from umibridge.config import parse_config
from umibridge.converters.validate import positional_first
from umibridge.publish.config_publish import PublishConfig
from umibridge.publish.hub import NotPublishable, run


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge publish``; exits 1 when the folder is not publishable."""
    argv = positional_first(list(sys.argv[1:] if argv is None else argv), "path")
    cfg = parse_config(PublishConfig, argv, prog="umibridge publish")
    try:
        p = run(cfg)
    except NotPublishable as e:
        print(f"umibridge publish: {e}", file=sys.stderr)
        return 1
    if cfg.dry_run:
        print(json.dumps(p, indent=2))
    else:
        print(f"published {p['n_files']} files ({p['total_bytes']} bytes) to {p['repo_id']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
