"""``umibridge train-policy --wandb true``: the Stage 2 records go to Weights & Biases, or the flag is refused.

wandb is not installed here (it is the ``wandb`` extra): the refusal is tested as a user meets it, and the
logging path against :class:`FakeWandbService`, a stand-in for the W&B network service injected as the
``wandb`` module.
"""

from __future__ import annotations

import importlib.machinery
import json
import re
import sys
import types
from pathlib import Path

import pytest
import torch
from test_policy import TinyLam

from umibridge import cli
from umibridge.config import ConfigError
from umibridge.features.store import FeatureStore
from umibridge.policy import train
from umibridge.policy.config_policy import RESUMABLE, PolicyTrainConfig
from umibridge.policy.data import MixtureConfig
from umibridge.policy.regularizer import RegularizerConfig
from umibridge.policy.teacher import LamTeacher


class FakeWandbService:
    """Stands in for the Weights & Biases network service: records what ``wandb.init`` and ``run.log`` get."""

    def __init__(self) -> None:
        self.inits: list[dict] = []
        self.logged: list[tuple[dict, int]] = []
        self.finished = 0

    def module(self) -> types.ModuleType:
        """A ``wandb`` module whose ``init`` returns a run that logs here (with a spec: ``find_spec`` sees it)."""
        service = self

        class Run:
            def log(self, data: dict, step: int) -> None:
                service.logged.append((dict(data), step))

            def finish(self) -> None:
                service.finished += 1

        def init(**kwargs) -> Run:
            service.inits.append(kwargs)
            return Run()

        module = types.ModuleType("wandb")
        module.__spec__ = importlib.machinery.ModuleSpec("wandb", None)
        module.init = init
        return module


def test_wandb_is_off_by_default_and_may_change_on_resume(tmp_path):
    cfg = PolicyTrainConfig(out=tmp_path, regularizer=RegularizerConfig(enabled=False))
    assert cfg.wandb is False and "wandb" in RESUMABLE
    cfg.check_loggers()  # off: nothing to install


def test_wandb_without_the_package_is_a_config_error_naming_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # importlib.util.find_spec("wandb") is then None
    cfg = PolicyTrainConfig(out=tmp_path, regularizer=RegularizerConfig(enabled=False), wandb=True)  # still builds
    with pytest.raises(ConfigError, match=re.escape("pip install 'umibridge[wandb]'")):
        cfg.check_loggers()


def test_train_policy_wandb_without_the_package_exits_2_before_any_io(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)
    out = tmp_path / "run"
    rc = cli.main(["train-policy", "--wandb", "true", "--regularizer.enabled", "false", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "--wandb true needs the wandb package" in err and "pip install 'umibridge[wandb]'" in err
    assert "Traceback" not in err
    assert not out.exists()


def test_every_stage2_record_is_logged_to_wandb(policy_world, tmp_path, monkeypatch):
    """Two regularized updates: W&B gets each metrics.jsonl record (loss terms, λs, lr, grad norm) at its step."""
    service = FakeWandbService()
    monkeypatch.setitem(sys.modules, "wandb", service.module())
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    out = tmp_path / "run"
    data = MixtureConfig(datasets=policy_world["datasets"], features=policy_world["features"],
                         filter=policy_world["filter"], feature_kind="cls")
    cfg = PolicyTrainConfig(out=out, teacher=out / "unused", data=data, steps=2, batch_size=2, save_every=1,
                            progress=False, wandb=True,
                            regularizer=RegularizerConfig(head_width=32, warmup_steps=1, ramp_steps=1))
    torch.manual_seed(123)
    dim = FeatureStore(policy_world["features"]).get("marvin", "left_wrist", 0).shape[-1]
    train.run(cfg, teacher=LamTeacher(TinyLam(feature_dim=dim)))

    assert len(service.inits) == 1 and service.finished == 1
    init = service.inits[0]
    assert init["project"] == "umibridge-policy" and init["dir"] == str(out)
    assert init["config"]["wandb"] is True and init["config"]["steps"] == 2
    assert not any("key" in k for k in init)  # the API key is wandb's own business (the environment)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r, r["step"]) for r in records] == service.logged
    for record, _ in service.logged:
        assert {"loss", "loss_R", "loss_align", "loss_policy_dyn", "lambda_align", "lambda_dyn", "lr",
                "grad_norm"} <= set(record)
    assert [r["lambda_align"] for r, _ in service.logged] == [0.0, 0.0]  # 1 warm-up update, then the ramp starts at 0
    assert Path(train.read_summary(out)["policy"]).is_dir()
