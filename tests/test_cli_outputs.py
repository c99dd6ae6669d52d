"""Nothing a user made is lost (diagrams/cli/outputs.py and the commands that use it): --overwrite removes
only what the earlier run's manifest lists, never an input, never a folder it did not make, and only once
the new run is validated; a refused command leaves nothing behind; each unchecked input is refused in one
line naming it. No procedure runs here (RunProcedure is replaced by a stand-in where a run must start)."""

import json
import os

import pytest

from lapclip.diagrams.cli import main
from lapclip.diagrams.cli.errors import UserError
from lapclip.diagrams.cli.outputs import MANIFEST, OutputPlan


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lapclip"), err
    for n in needles:
        assert n in err, err
    return err


def earlier_run(out, files=("report.json", "log.mcap", "summary.json", "phantom_3/report.json")):
    plan = OutputPlan(out, files, command="simulate").check()
    plan.commit()
    for f in files:
        (out / f).write_text("earlier")


def test_check_writes_nothing_and_refuses_a_non_empty_folder(tmp_path):
    OutputPlan(tmp_path / "new", ["report.json"], command="simulate").check()
    assert not (tmp_path / "new").exists()                       # checking makes no folder
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not empty.*--overwrite"):
        OutputPlan(tmp_path / "busy", ["report.json"], command="simulate").check()
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="is a file"):
        OutputPlan(tmp_path / "file", ["report.json"], command="simulate").check()


def test_overwrite_removes_only_the_earlier_runs_files(tmp_path):
    out = tmp_path / "out"
    earlier_run(out)
    (out / "notes.txt").write_text("mine")
    (out / "phantom_mine").mkdir()
    (out / "phantom_mine" / "phantom.json").write_text("{}")
    (out / "phantom_3" / "my_figure.png").write_text("mine")    # the user's file in the run's folder
    plan = OutputPlan(out, ["report.json", "log.mcap"], command="simulate", overwrite=True,
                      inputs=[out / "phantom_mine"]).check()
    assert (out / "summary.json").exists()                       # still there until the commit
    plan.commit()
    assert not (out / "summary.json").exists() and not (out / "report.json").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "phantom_mine" / "phantom.json").exists()
    assert (out / "phantom_3" / "my_figure.png").exists()        # a folder with the user's files stays
    assert json.loads((out / MANIFEST).read_text())["files"][0] == ".log.mcap.tmp"


def test_overwrite_never_replaces_a_file_no_run_wrote(tmp_path):
    (tmp_path / "report.json").write_text("the user's own")
    with pytest.raises(UserError, match="no earlier run there wrote"):
        OutputPlan(tmp_path, ["report.json"], command="simulate", overwrite=True).check()
    assert (tmp_path / "report.json").read_text() == "the user's own"


def test_an_input_inside_out_is_never_removed(tmp_path):
    out = tmp_path / "out"
    earlier_run(out, files=("report.json", "phantom_mine/phantom.json"))
    plan = OutputPlan(out, ["report.json"], command="simulate", overwrite=True,
                      inputs=[out / "phantom_mine"]).check()
    plan.commit()
    assert (out / "phantom_mine" / "phantom.json").read_text() == "earlier"
    with pytest.raises(UserError, match="inside one of its own inputs"):
        OutputPlan(out, ["phantom_mine/report.json"], command="simulate", overwrite=True,
                   inputs=[out / "phantom_mine"]).check()


@pytest.fixture
def stand_in_procedure(monkeypatch):
    """RunProcedure replaced: writes a report and returns it (the CLI's own logic is what is tested)."""
    import lapclip.diagrams.procedure as procedure
    calls = []

    def run(scenario, *, out_dir, **kw):
        calls.append(out_dir)
        report = {"clips": [], "success_count": 1, "closed_count": 1, "ground_truth": True, "clip_count": 1,
                  "wall_s": 0.0, "sim_s": 0.0, "phantom_seed": 0, "status": "completed"}
        (out_dir / "report.json").write_text(json.dumps(report))
        return report
    monkeypatch.setattr(procedure, "RunProcedure", run)
    return calls


def test_simulate_overwrite_keeps_the_users_phantom(tmp_path, stand_in_procedure):
    out = tmp_path / "OUT"
    earlier_run(out)
    (out / "phantom_mine").mkdir()
    (out / "phantom_mine" / "phantom.json").write_text("{}")
    rc = main(["simulate", "--phantom", str(out / "phantom_mine"), "--out", str(out), "--overwrite"])
    assert rc == 0 and stand_in_procedure == [out]
    assert (out / "phantom_mine" / "phantom.json").exists()
    assert not (out / "summary.json").exists()                    # the earlier run's, not rewritten: gone
    assert json.loads((out / "report.json").read_text())["status"] == "completed"


def test_a_refused_overwrite_leaves_the_earlier_run(tmp_path, capsys, stand_in_procedure):
    out = tmp_path / "OUT"
    earlier_run(out)
    before = sorted(p.name for p in out.rglob("*"))
    rc = main(["simulate", "--set", "{segmenter: {weights: /nonexistent/w.pt}}", "--out", str(out), "--overwrite"])
    assert rc == 1
    one_line_error(capsys, "segmenter.weights")
    rc = main(["run", "--set", "{hardware: {lcm_bus: default}}", "--wait-status-s", "0.2", "--out", str(out),
               "--overwrite"])                                      # no robot: refused
    assert rc == 1
    one_line_error(capsys, "no PANDA_STATUS")
    assert sorted(p.name for p in out.rglob("*")) == before
    assert (out / "report.json").read_text() == "earlier" and not stand_in_procedure


@pytest.mark.parametrize("argv, needle", [
    (["run", "--set", "{hardware: {lcm_bus: default}}", "--wait-status-s", "0.2"], "no PANDA_STATUS"),
    (["run", "--wait-status-s", "-1"], "--wait-status-s"),
    (["run", "--wait-status-s", "nan"], "--wait-status-s"),
    (["simulate", "--set", "{operator: {max_clips: -1}}"], "operator.max_clips"),
    (["simulate", "--phantoms", "0"], "--phantoms"),
    (["generate", "--kind", "phantom", "--count", "2", "--seed", "-7"], "--seed"),
    (["generate", "--kind", "phantom", "--count", "0"], "--count"),
])
def test_a_refused_command_leaves_no_folder_behind(argv, needle, tmp_path, capsys):
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 1
    one_line_error(capsys, needle)
    assert not out.exists()


def test_generate_with_bad_arguments_leaves_no_manifest_to_refuse_the_corrected_one(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    assert main(["generate", "--kind", "phantom", "--count", "1", "--seed", "-7", "--out", str(out)]) == 1
    assert not any(out.iterdir())
    capsys.readouterr()


def test_train_refuses_a_folder_holding_a_run_without_resume(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"state")
    rc = main(["train", "pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert rc == 1
    one_line_error(capsys, "holds a training run", "--resume")
    assert (tmp_path / "run" / "last.pt").read_bytes() == b"state"
    assert main(["train", "pretrain", "--data", str(tmp_path), "--hold-out", "1.5", "--out", str(tmp_path / "t")]) == 1
    one_line_error(capsys, "--hold-out")


def test_repair_log_refuses_what_is_not_mcap_and_leaves_a_complete_log(tmp_path, capsys):
    from lapclip.systems.logger.mcap_log import McapLog
    tiny = tmp_path / "notes.mcap"
    tiny.write_bytes(b"hello")
    assert main(["repair-log", str(tiny)]) == 1
    one_line_error(capsys, "not an MCAP file")
    assert tiny.read_bytes() == b"hello"
    log = tmp_path / "log.mcap"
    with McapLog(log) as m:
        m.log_scenario(0.0, "a: 1\n")
    before, mtime = log.read_bytes(), log.stat().st_mtime_ns
    assert main(["repair-log", str(log)]) == 0
    assert "left as it is" in capsys.readouterr().out
    assert log.read_bytes() == before and log.stat().st_mtime_ns == mtime
    (tmp_path / "taken.mcap").write_text("mine")
    assert main(["repair-log", str(log), "--out", str(tmp_path / "taken.mcap")]) == 1
    one_line_error(capsys, "already exists")


def test_evaluate_refuses_samples_that_are_not_its_manifests(tmp_path, capsys):
    from lapclip.diagrams.experiments.generate import check_samples_match_manifest, generate
    a = tmp_path / "a"
    generate("phantom", 1, 1, a, progress=False, scene="test")
    check_samples_match_manifest(a)
    b = tmp_path / "b"
    generate("phantom", 1, 2, b, progress=False, scene="test")
    os.replace(b / "sample_000000.npz", a / "sample_000000.npz")   # seed 2's sample in seed 1's folder
    with pytest.raises(ValueError, match="another dataset"):
        check_samples_match_manifest(a)
    assert main(["evaluate", "--data", str(a), "--oracle", "--json", str(tmp_path / "e.json")]) == 1
    one_line_error(capsys, "another dataset")
    assert not (tmp_path / "e.json").exists()


def test_calibrate_refuses_a_bad_limit_and_writes_nothing(tmp_path, capsys):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("0,0,0,0,0,0\n")
    assert main(["calibrate", str(pairs), "--max-rms-mm", "-1", "--json", str(tmp_path / "c.json")]) == 1
    one_line_error(capsys, "--max-rms-mm")
    assert not (tmp_path / "c.json").exists()


def test_import_real_keeps_a_cloud_whose_name_says_target(tmp_path):
    from lapclip.diagrams.experiments.import_real import recording_files
    for name in ("scene_target_area.ply", "rec1.ply", "rec1_target1.ply", "rec1_target2.pcd", "notes.txt"):
        (tmp_path / name).write_text("")
    assert [p.name for p in recording_files(tmp_path)] == ["rec1.ply", "scene_target_area.ply"]
