"""Figure helpers: every logged loss term has a readable name."""

from __future__ import annotations

import re
from pathlib import Path

import umibridge.lam.losses
from umibridge.plotting import LOSS_NAMES, loss_figure_title, readable_loss_name


def test_every_stage1_term_has_a_readable_name():
    source = Path(umibridge.lam.losses.__file__).read_text()
    keys = set(re.findall(r'terms\["(\w+)"\]', source)) | set(re.findall(r'\{"(\w+)": residual_loss', source))
    assert {"dyn_head", "act_head", "eh_ego_to_head", "hw_wrist_to_head", "total"} <= keys  # the parse still works
    for key in keys:
        assert key in LOSS_NAMES, key
        assert readable_loss_name(key) != key
    assert readable_loss_name("eh_ego_to_head") == "L_EH ego→head"
    assert readable_loss_name("act_head").startswith("L_U") and "head" in readable_loss_name("act_head")
    assert readable_loss_name("total_umi") == "L_S1 total (umi batches)"
    assert readable_loss_name("something_new") == "something_new"  # unknown: shown as logged


def test_stage2_terms_and_titles():
    assert readable_loss_name("loss_R").startswith("L_R")
    assert readable_loss_name("lambda_align").startswith("λ_A") and readable_loss_name("lambda_dyn").startswith("λ_D")
    assert loss_figure_title("Stage 1 (LAM)", "full", 2000) == "Stage 1 (LAM) losses: variant full, 2000 updates"
    assert loss_figure_title("Stage 2") == "Stage 2 losses"
