"""Presets: complete params files; applying one keeps the user's environment."""

from __future__ import annotations

import shutil

import yaml

from conftest import ROOT
from pipeline.params import load_params, parse_params


def test_default_preset_is_params_yaml():
    shipped = yaml.safe_load((ROOT / "params.yaml").read_text())
    default = yaml.safe_load((ROOT / "presets" / "default.yaml").read_text())
    assert parse_params(default) == parse_params(shipped)


def test_paper_preset_is_the_papers_configuration():
    p = parse_params(yaml.safe_load((ROOT / "presets" / "paper.yaml").read_text()))
    assert p.plan.planner == "RRT" and p.plan.restarts == 1
    assert p.midpoints.depth == 2
    assert p.train.hidden_layers == 4 and p.train.hidden_units == 30 and p.train.batch_size == 50
    assert p.sample.n_pairs == 1100 and p.train.n_test == 100


def test_apply_preset_keeps_env_and_refuses_unknown(workspace):
    shutil.copytree(ROOT / "presets", workspace.path / "presets")
    workspace.write_params("data/envs/paper3d.yaml")
    out = workspace.cli("preset", "paper", check=True)
    assert "paper" in out.stdout
    # the replaced file's own values are listed: a user's edits are not lost unseen
    assert "the values it replaced (old -> new):" in out.stdout, out.stdout
    assert "\n  plan.restarts: 2 -> 1\n" in out.stdout and "env:" not in out.stdout.split("\n", 1)[1]
    p = load_params(workspace.path / "params.yaml")
    assert p.env == "data/envs/paper3d.yaml" and p.plan.restarts == 1 and p.midpoints.depth == 2
    text = (workspace.path / "params.yaml").read_text()
    assert "# Preset 'paper'" in text  # comments survive
    bad = workspace.cli("preset", "fastest")
    assert bad.returncode == 4 and "unknown preset 'fastest'" in bad.stderr
    assert "available: default, paper" in bad.stderr
