"""The CI's demo report checker (.ci/check_report.py) flags missing stages and reported errors."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

CHECKER = Path(__file__).resolve().parents[1] / ".ci" / "check_report.py"


def _checker():
    spec = importlib.util.spec_from_file_location("check_report", CHECKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_check_report_passes_a_full_report_and_names_what_is_wrong(tmp_path):
    check = _checker()
    good = {s: {"seconds": 1.0} for s in check.STAGES}
    good["convert"] = {"egodex": {"episodes": 3}, "hifi_umi": {"episodes": 2}}
    good["policy"] = {"seconds": 1.0, "trained_vlm_params": 169408}
    assert check.problems(good) == []
    frozen = {**good, "policy": {"seconds": 1.0, "trained_vlm_params": 0}}  # Stage 2 with the VLM frozen
    assert check.problems(frozen) == ["policy.trained_vlm_params = 0: the VLM was not trained"]
    bad = {**good, "pair": {}, "features": {"stages": {"error": "OSError: boom"}},
           "convert": {"egodex": {"episodes": 0}}}
    del bad["deploy"]
    found = check.problems(bad)
    assert any("'pair'" in p for p in found) and any("'deploy'" in p for p in found)
    assert "features.stages.error = OSError: boom" in found and "convert.egodex: 0 episodes" in found
    path = tmp_path / "report.json"
    path.write_text(json.dumps(good))
    assert check.main(["x", str(path)]) == 0
    assert check.main(["x", str(tmp_path / "missing.json")]) == 1
