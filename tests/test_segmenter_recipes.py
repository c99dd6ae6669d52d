"""Training recipes: `lapclip train finetune --data D` without flags is the recommended recipe, --recipe paper
the paper's; explicit flags win; the checkpoint records the recipe."""

import argparse

import pytest
from test_segmenter_train import make_dataset

from lapclip.diagrams.cli import main
from lapclip.diagrams.cli.errors import UserError
from lapclip.diagrams.cli.train import add_train_arguments, config_from_args
from lapclip.systems.segmenter.checkpoint import read_checkpoint
from lapclip.systems.segmenter.segmenter import weights_dir
from lapclip.systems.segmenter.training.recipes import apply_recipe, recipe_defaults


def _args(*argv):
    p = argparse.ArgumentParser()
    add_train_arguments(p)
    return p.parse_args(list(argv))


def test_finetune_without_flags_is_the_recommended_recipe():
    cfg, init = config_from_args(_args("finetune", "--data", "D"))
    assert cfg.recipe == "recommended" and cfg.merge_mode == "probability"
    assert cfg.epochs == 120 and cfg.lr == pytest.approx(5e-4)
    a = cfg.augment
    assert (a.max_patches, a.rotate_deg, a.shear, a.stretch, a.jitter_m) == (0, 0.0, 0.0, 0.0, 0.0)
    assert init == str(weights_dir() / "ptnet_wide.pt")


def test_paper_recipe_and_explicit_flags_win():
    cfg, init = config_from_args(_args("finetune", "--data", "D", "--recipe", "paper"))
    assert (cfg.recipe, cfg.merge_mode, cfg.epochs, cfg.lr) == ("paper", "logit", 50, pytest.approx(2.5e-4))
    assert cfg.augment.rotate_deg == 45.0 and cfg.augment.max_patches == 0
    assert init.endswith("ptnet_synthetic.pt")
    cfg, init = config_from_args(_args("finetune", "--data", "D", "--epochs", "7", "--merge", "logit",
                                       "--init", "ptnet_synthetic.pt"))
    assert (cfg.recipe, cfg.epochs, cfg.merge_mode) == ("recommended", 7, "logit")
    assert cfg.lr == pytest.approx(5e-4) and init.endswith("ptnet_synthetic.pt")
    pre, init = config_from_args(_args("pretrain", "--data", "D"))
    assert pre.epochs == 30 and pre.merge_mode == "logit" and init is None and pre.augment.max_patches > 0


def test_bad_recipe_inputs_are_refused():
    with pytest.raises(UserError, match="no such checkpoint"):
        config_from_args(_args("finetune", "--data", "D", "--init", "no_such_weights.pt"))
    with pytest.raises(ValueError, match="unknown recipe"):
        recipe_defaults("fast", "finetune")
    with pytest.raises(ValueError, match="not training settings"):
        apply_recipe("recommended", "finetune", {"epoch": 3})


def test_cli_finetune_records_the_recipe(tmp_path):
    data = make_dataset(tmp_path / "d", 4, n=300)
    out = tmp_path / "ft"
    assert main(["train", "finetune", "--data", str(data), "--out", str(out), "--epochs", "1", "--batch", "2",
                 "--points", "256", "--max-steps", "1", "--hold-out", "0.25", "--no-progress"]) == 0
    ck = read_checkpoint(out / "model.pt")
    assert ck["merge_mode"] == "probability"
    assert ck["train_info"]["config"]["recipe"] == "recommended"
