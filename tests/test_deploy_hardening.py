"""``umibridge deploy`` with a broken policy folder: one line naming the missing file, never a Hub lookup.

The folders here hold the files LeRobot's ``save_pretrained`` writes (names and JSON layout) with stand-in
contents: :func:`~umibridge.deploy.policies.check_policy_folder` runs before LeRobot loads anything, so the
weights are never read. tests/test_deploy_policy.py checks the same on a real exported SmolVLA folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from umibridge import cli

NORMALIZER = "policy_preprocessor_step_5_normalizer_processor.safetensors"
UNNORMALIZER = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


def policy_folder(root: Path, vlm: str | None = None, tokenizer: str | None = None) -> Path:
    """A policy folder's file set as LeRobot writes it (a SmolVLA: config, weights, two processors, statistics)."""
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"type": "smolvla", "vlm_model_name": vlm or str(root),
                                                  "pretrained_path": None}))
    (root / "model.safetensors").write_bytes(b"\0" * 16)
    tok = {"registry_name": "tokenizer_processor", "config": {"tokenizer_name": tokenizer or str(root)}}
    pre = {"name": "policy_preprocessor", "steps": [{"registry_name": "to_batch_processor", "config": {}}, tok,
                                                    {"registry_name": "normalizer_processor", "config": {},
                                                     "state_file": NORMALIZER}]}
    post = {"name": "policy_postprocessor", "steps": [{"registry_name": "unnormalizer_processor", "config": {},
                                                       "state_file": UNNORMALIZER}]}
    (root / "policy_preprocessor.json").write_text(json.dumps(pre))
    (root / "policy_postprocessor.json").write_text(json.dumps(post))
    for name in (NORMALIZER, UNNORMALIZER):
        (root / name).write_bytes(b"\0" * 16)
    return root


def deploy(policy: Path, tmp_path: Path, capsys) -> tuple[int, str]:
    argv = ["deploy", f"--policy={policy}", f"--dataset={tmp_path / 'no_dataset'}", "--robot.type=marvin",
            "--dry-run", "--steps=2", f"--robot.calibration_dir={tmp_path / 'calib'}"]
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # parse_config exits 2 after printing its one line
        rc = e.code
    return rc, capsys.readouterr().err


def assert_one_line(rc, err: str, *named: str) -> str:
    assert rc not in (0, None), err
    assert "Traceback" not in err and "LocalEntryNotFoundError" not in err and "Repo id" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for text in named:
        assert text in lines[0], lines[0]
    return lines[0]


def test_complete_folder_passes_the_check(tmp_path):
    from umibridge.deploy.policies import check_policy_folder

    folder = policy_folder(tmp_path / "policy")
    assert check_policy_folder(str(folder)) == folder


@pytest.mark.parametrize("missing", ["model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
                                     NORMALIZER, UNNORMALIZER])
def test_a_missing_file_is_one_line_naming_it(tmp_path, capsys, missing):
    folder = policy_folder(tmp_path / "policy")
    (folder / missing).unlink()
    rc, err = deploy(folder, tmp_path, capsys)
    line = assert_one_line(rc, err, missing, str(folder))
    assert rc == 2 and line.startswith("umibridge deploy: error:"), line


def test_a_missing_local_vlm_or_tokenizer_is_named_not_looked_up_on_the_hub(tmp_path, capsys):
    gone = tmp_path / "outputs/demo/vlm"  # the tiny VLM the exported config points at, deleted since
    rc, err = deploy(policy_folder(tmp_path / "a", vlm=str(gone)), tmp_path, capsys)
    assert_one_line(rc, err, "vlm_model_name", str(gone), "does not exist")
    rc, err = deploy(policy_folder(tmp_path / "b", tokenizer=str(gone)), tmp_path, capsys)
    assert_one_line(rc, err, "tokenizer_name", str(gone), "policy_preprocessor.json")


def test_a_hub_model_name_is_left_to_lerobot(tmp_path):
    from umibridge.deploy.policies import check_policy_folder

    folder = policy_folder(tmp_path / "policy", vlm="HuggingFaceTB/SmolVLM2-500M-Video-Instruct",
                           tokenizer="HuggingFaceTB/SmolVLM2-500M-Video-Instruct")
    assert check_policy_folder(folder) == folder


@pytest.mark.parametrize("state", ["does not exist", "has no config.json", "is not a folder"])
def test_a_policy_path_that_is_not_a_policy_folder_is_named(tmp_path, capsys, state):
    path = tmp_path / "policy"
    if state == "has no config.json":
        path.mkdir()
    elif state == "is not a folder":
        path.write_text("x")
    rc, err = deploy(path, tmp_path, capsys)
    assert_one_line(rc, err, str(path), state)


@pytest.mark.parametrize(("name", "text"), [("config.json", "{not json"), ("policy_preprocessor.json", "[]"),
                                            ("policy_postprocessor.json", '{"steps": 3}')])
def test_an_unreadable_json_is_named(tmp_path, capsys, name, text):
    folder = policy_folder(tmp_path / "policy")
    (folder / name).write_text(text)
    rc, err = deploy(folder, tmp_path, capsys)
    assert_one_line(rc, err, name)
