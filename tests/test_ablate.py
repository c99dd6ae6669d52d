"""lapclip ablate end to end on a tiny set: one seed, a few steps; the table's structure, and that each
variant really changed the training (merge mode / augmentation / depth recorded, losses differ)."""

import json

import pytest

from lapclip.diagrams.cli import main
from lapclip.diagrams.experiments.ablate import TABLES, interval, runs_of


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from test_segmenter_train import make_dataset

    from lapclip.systems.segmenter.config import TrainConfig
    from lapclip.systems.segmenter.training.trainer import train

    root = tmp_path_factory.mktemp("ablate")
    syn = make_dataset(root / "syn", 4, n=256, kind="synthetic")
    ft = make_dataset(root / "ft", 4, n=256, seed0=20)
    test = make_dataset(root / "test", 2, n=256, seed0=40)
    train(TrainConfig(stage="pretrain", epochs=1, batch=2, points=256, hold_out=0.0, max_steps_per_epoch=2,
                      threads=1), syn, root / "pre", progress=False)
    return root, syn, ft, test


def _run(root, table, extra=()):
    return main(["ablate", table, "--seeds", "1", "--out", str(root / "out"), "--ft-data", str(root / "ft"),
                 "--test-data", str(root / "test"), "--init", str(root / "pre" / "model.pt"), "--epochs", "2",
                 "--max-steps", "2", "--points", "256", "--threads", "1", *extra])


def test_merging_table_end_to_end(tiny):
    root, syn, *_ = tiny
    assert _run(root, "merging", ["--synthetic", str(syn), "--pretrain-epochs", "1"]) == 0
    table = json.loads((root / "out" / "merging" / "table.json").read_text())
    assert [r["variant"] for r in table["rows"]] == [v.name for v in TABLES["merging"]]
    assert all(r["seeds"] == 1 and set(r["success_rate"]) == {"mean", "ci95"} for r in table["rows"])
    assert (root / "out" / "merging" / "table.md").read_text().count("\n") == 2 + len(TABLES["merging"])
    assert (root / "out" / "merging" / "table.png").is_file()
    runs = {v.slug: json.loads((root / "out" / "merging" / v.slug / "seed0" / "metrics.json").read_text())
            for v in TABLES["merging"]}
    assert runs["logit-merging"]["config"]["merge_mode"] == "logit"
    assert runs["probability-merging"]["config"]["merge_mode"] == "probability"
    assert runs["no-additional-classes"]["config"]["num_classes"] == 3
    assert runs["no-pre-training"]["init"] is None and runs["pretrained-only"]["finetuned"] is False
    assert runs["logit-merging"]["last_epoch"]["train_loss"] != runs["probability-merging"]["last_epoch"]["train_loss"]
    assert (root / "out" / "pretrain" / "3class" / "done.json").is_file()
    # Resumable: a second call finds every run done and only rebuilds the table.
    mtime = (root / "out" / "merging" / "logit-merging" / "seed0" / "metrics.json").stat().st_mtime
    assert _run(root, "merging", ["--synthetic", str(syn)]) == 0
    assert (root / "out" / "merging" / "logit-merging" / "seed0" / "metrics.json").stat().st_mtime == mtime


def test_depth_shards_and_collect(tiny):
    root, *_ = tiny
    assert _run(root, "depth", ["--shard", "0/2"]) == 0 and _run(root, "depth", ["--shard", "1/2"]) == 0
    assert main(["ablate", "depth", "--seeds", "1", "--out", str(root / "out"), "--ft-data", "x", "--test-data", "y",
                 "--collect"]) == 0
    rows = json.loads((root / "out" / "depth" / "table.json").read_text())["rows"]
    assert all(r["seeds"] == 1 for r in rows)
    stages = [json.loads((root / "out" / "depth" / v.slug / "seed0" / "metrics.json").read_text())
              ["config"]["finetune_up_stages"] for v in TABLES["depth"]]
    assert stages == [1, 2, 3, -1]


def test_table_helpers_and_errors(capsys):
    m, h = interval([0.5, 0.7, 0.9])
    assert m == pytest.approx(0.7) and 0.2 < h < 0.6          # t(0.975, 2) = 4.30: 4.30 * 0.2 / sqrt(3)
    assert len(runs_of("augmentation", 3)) == 15
    assert main(["ablate", "regression", "--ft-data", "x", "--test-data", "y"]) == 1
    assert "--ft-data x: no such folder" in capsys.readouterr().err
    assert main(["ablate", "nope", "--ft-data", "x", "--test-data", "y"]) == 1


def test_regression_table_scores_both_methods_at_1_mm(tiny):
    root, *_ = tiny
    assert _run(root, "regression") == 0
    table = json.loads((root / "out" / "regression" / "table.json").read_text())
    assert [r["variant"] for r in table["rows"]] == ["segmentation + splines", "target-point regression"]
    seg, reg = (json.loads((root / "out" / "regression" / v.slug / "seed0" / "metrics.json").read_text())
                for v in TABLES["regression"])
    for r in (seg, reg):
        assert r["target_success_rate"] is not None and 0.0 <= r["target_success_rate"] <= 1.0
    assert reg["miou"] is None and "train_chamfer_mm" in reg["last_epoch"]     # it really trained the regressor
    assert (root / "out" / "regression" / "target-point-regression" / "seed0" / "regressor.pt").is_file()
    md = (root / "out" / "regression" / "table.md").read_text()
    assert "target_success_rate" in md
    # Tables show only the metrics their runs have: the merging table has no 1 mm target scores.
    assert "target_success_rate" not in (root / "out" / "merging" / "table.md").read_text()


def test_summary_draws_every_table_on_disk(tiny, capsys):
    root, *_ = tiny
    assert _run(root, "depth") == 0                       # (resumable: done already when the test above ran)
    fig = root / "summary.png"
    assert main(["ablate", "summary", "--collect", "--out", str(root / "out"), "--figure", str(fig)]) == 0
    assert "depth" in capsys.readouterr().out and fig.stat().st_size > 10_000
    assert main(["ablate", "summary", "--out", str(root / "out")]) == 1             # nothing runs without --collect
    assert main(["ablate", "summary", "--collect", "--out", str(root / "empty")]) == 1
    assert "no table.json" in capsys.readouterr().err
