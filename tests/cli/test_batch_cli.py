"""batch, merge and study commands on the bundled sample (few iterations; the loop is tested elsewhere)."""

from click.testing import CliRunner

from poserefine.io.bop_files import PoseEstimate, read_results_csv, write_results_csv
from poserefine.cli.main import cli
from poserefine.runs.study import perturbed_estimates
from tests.conftest import FOAM_BRICK, YCBV, make_folder

FAST = ["--iters", "2", "--disable", "perceptual"]


def test_batch_shards_merge_and_rerun(tmp_path, ycbv):
    init = tmp_path / "init.csv"
    write_results_csv(init, perturbed_estimates(ycbv, 3, 10.0, 10.0, seed=1))
    runner = CliRunner()
    res = runner.invoke(cli, ["batch", str(YCBV), "--split", "test", "--init", str(init), "--masks", "mask_visib",
                              "--objects", "8,21", "--out", str(tmp_path / "a")] + FAST)
    assert res.exit_code == 0, res.output
    assert "2 instances: 0 already done, 2 refined" in res.output and "refined poses" in res.output
    assert sorted(r.obj_id for r in read_results_csv(tmp_path / "a" / "results.csv")) == [8, 21]
    again = runner.invoke(cli, ["batch", str(YCBV), "--split", "test", "--init", str(init), "--masks", "mask_visib",
                                "--objects", "8,21", "--out", str(tmp_path / "a")] + FAST)
    assert again.exit_code == 0 and "2 already done, 0 refined" in again.output
    # the library names its inputs, the CLI shows them as flags
    other = runner.invoke(cli, ["batch", str(YCBV), "--split", "test", "--init", str(init), "--masks", "mask_visib",
                                "--objects", "8,21", "--out", str(tmp_path / "a"), "--iters", "3", "--disable", "perceptual"])
    assert other.exit_code == 2 and "error: --out: " in other.output and "config.iters: 2 -> 3" in other.output
    bad = runner.invoke(cli, ["batch", str(YCBV), "--init", str(init), "--shard", "x", "--out", str(tmp_path / "b")] + FAST)
    assert bad.exit_code == 2 and "error: --shard: expected i/n" in bad.output
    # shard 2 of 2 of a one-image dataset is empty: unusable input, exit code 2 with the reason
    empty = runner.invoke(cli, ["batch", str(YCBV), "--init", str(init), "--shard", "2/2", "--out", str(tmp_path / "b")] + FAST)
    assert empty.exit_code == 2 and "shard 2/2" in empty.output
    merged = runner.invoke(cli, ["merge", str(tmp_path / "a"), "--out", str(tmp_path / "merged.csv")])
    assert merged.exit_code == 0 and "2 estimates in 1 images" in merged.output
    assert (tmp_path / "merged_instances.csv").exists()


def test_batch_on_a_plain_folder_with_fallback_masks(tmp_path, ycbv):
    root = make_folder(tmp_path, with_camera=False, with_models=False, name="000004")
    gt = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    est = perturbed_estimates(ycbv, 3, 5.0, 5.0, seed=0)[2]
    write_results_csv(root / "init.csv", [PoseEstimate(0, 4, 1, est.pose)])
    res = CliRunner().invoke(cli, ["batch", str(root), "--K", "1066.778,1067.487,312.9869,241.3109", "--depth-scale", "0.1",
                                   "--model", str(YCBV / "models" / "obj_000021.ply"), "--out", str(tmp_path / "o")] + FAST)
    assert res.exit_code == 0, res.output
    row = read_results_csv(tmp_path / "o" / "results.csv")[0]
    assert (row.scene_id, row.im_id, row.obj_id) == (0, 4, 1)
    assert abs(row.pose.t - gt.pose.t).max() < 0.02


def test_batch_exits_1_when_nothing_succeeds(tmp_path, ycbv):
    init = tmp_path / "init.csv"
    write_results_csv(init, [PoseEstimate(1, 1, 5, perturbed_estimates(ycbv, 1, 5.0, 5.0, seed=0)[0].pose)])
    res = CliRunner().invoke(cli, ["batch", str(YCBV), "--init", str(init), "--masks", "mask_visib",
                                   "--out", str(tmp_path / "o")] + FAST)
    assert res.exit_code == 1
    assert "failed 000001_000001_000005_00" in res.output and "no ground-truth instance of object 5" in res.output


def test_study_command_writes_figure_and_table(tmp_path):
    res = CliRunner().invoke(cli, ["study", str(YCBV), "--n", "2", "--iters", "1", "--only", "mask", "--only", "geom",
                                   "--ablate", "--out", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert "| w/o L_mask |" in res.output and "| L_self (all terms) |" in res.output
    assert (tmp_path / "s" / "study.png").stat().st_size > 10_000
