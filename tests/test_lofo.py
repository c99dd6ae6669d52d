"""lapclip lofo: the leave-one-family-out protocol end to end on a tiny setting, test sets measured once."""

import argparse
import json

import pytest

from lapclip.diagrams.cli.lofo import add_lofo_arguments, run_lofo
from lapclip.diagrams.experiments.lofo import LofoError, LofoSettings
from lapclip.systems.segmenter.segmenter import resolve_weights

TINY = ["--families", "tray", "--counts", "1,2", "--test", "2,31,2", "--finetune", "2,21,2", "--validation",
        "2,51,2", "--decodes", "region,middle", "--tta", "1", "--finetuned-tta", "1", "--epochs", "1", "--max-steps",
        "1", "--points", "256", "--threads", "1"]


def _args(argv):
    parser = argparse.ArgumentParser()
    add_lofo_arguments(parser)
    return parser.parse_args(argv)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lofo")
    args = _args(["--init", "ptnet_wide.pt", "--out", str(out / "run"), *TINY])
    assert run_lofo(args) == 0
    return out / "run", json.loads((out / "run" / "lofo.json").read_text())


def test_lofo_runs_end_to_end(tiny_run):
    out, res = tiny_run
    assert res["format"] == "lapclip-lofo/1"
    tray = res["held_out"]["tray"]
    assert set(tray["finetuned"]) == {"1", "2"}
    for fig in [tray["zero_shot"], *tray["finetuned"].values()]:
        assert fig["n_clouds"] == 2
        assert 0.0 <= fig["success_rate"] <= fig["success_rate_any_identity"] <= 1.0
    assert "--family tray --count 2 --seed 31" in tray["test"]["command"]
    # the zero-shot choice was made on the validation set of the training distribution (the grammar)
    val = res["validation"]
    assert "--family grammar" in val["command"] and [c["decode"] for c in val["candidates"]] == ["region", "middle"]
    assert val["chosen"]["decode"] in ("region", "middle") and tray["zero_shot"]["decode"] == val["chosen"]["decode"]
    assert set(tray["goals_met"]) == {"zero_shot_success_rate_any_identity"}
    assert (out / "finetune" / "tray_2" / "model.pt").is_file()
    assert len(list((out / "ft_data" / "tray_1").glob("sample_*.npz"))) == 1


def test_lofo_measures_each_test_set_once(tiny_run):
    out, res = tiny_run
    stamp = res["held_out"]["tray"]["zero_shot"]["measured_utc"]
    args = _args(["--init", "ptnet_wide.pt", "--out", str(out), *TINY])
    assert run_lofo(args) == 0                        # a second run reuses every measurement
    again = json.loads((out / "lofo.json").read_text())
    assert again["held_out"]["tray"]["zero_shot"]["measured_utc"] == stamp
    assert again["held_out"]["tray"]["finetuned"] == res["held_out"]["tray"]["finetuned"]


def test_lofo_refuses_bad_settings(tmp_path, capsys):
    wide = resolve_weights("ptnet_wide.pt")
    for kw, msg in ((dict(families=("grammar",)), "training distribution"), (dict(families=("nope",)), "unknown"),
                    (dict(counts=(61,)), "--counts"), (dict(test=(72, 21, 12)), "test seed"),
                    (dict(decodes=()), "--decodes")):
        with pytest.raises(LofoError, match=msg):
            LofoSettings(checkpoint=wide, out=tmp_path, **kw).check()
    assert run_lofo(_args(["--init", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")])) == 1
    assert run_lofo(_args(["--init", "ptnet_wide.pt", "--out", str(tmp_path / "o"), "--test", "1,2"])) == 1
    assert run_lofo(_args(["--init", "ptnet_wide.pt", "--out", str(tmp_path / "o"), "--decodes", "best"])) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("lapclip lofo: error:") for e in err)
    assert not (tmp_path / "o").exists()
