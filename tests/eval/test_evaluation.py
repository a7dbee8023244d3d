import math

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from poserefine.io.bop_files import PoseEstimate, write_results_csv
from poserefine.cli.main import cli
from poserefine.geometry.pose import Pose
from poserefine.eval.evaluation import evaluate, format_table, summarize
from tests.conftest import YCBV


def perturbed(ycbv, rot_deg: float, trans: np.ndarray) -> list[PoseEstimate]:
    out = []
    for inst in ycbv.instances(1, 1):
        dR = Rotation.from_euler("x", rot_deg, degrees=True).as_matrix()
        out.append(PoseEstimate(1, 1, inst.obj_id, Pose(dR @ inst.pose.R, inst.pose.t + trans), time=0.1))
    return out


def test_exact_gt_scores_perfect(ycbv):
    res = evaluate(ycbv, perturbed(ycbv, 0.0, np.zeros(3)))
    s = summarize(res)
    assert s["mean"]["add_recall"] == 100.0 and s["mean"]["mean_add_mm"] == pytest.approx(0.0, abs=1e-9)


def test_translation_only_error_is_exact_and_thresholded(ycbv):
    # 8 mm off: below 0.1 x diameter for every object (diameters 103-125 mm); 12 mm: above for obj 8 (114 mm)
    near = summarize(evaluate(ycbv, perturbed(ycbv, 0.0, np.array([0.0, 0.008, 0.0]))))
    far = summarize(evaluate(ycbv, perturbed(ycbv, 0.0, np.array([0.0, 0.0, 0.012]))))
    assert near["obj_8"]["mean_add_mm"] == pytest.approx(8.0, abs=1e-6)
    assert near["obj_8"]["mean_trans_err_mm"] == pytest.approx(8.0, abs=1e-6)
    assert near["mean"]["add_recall"] == 100.0
    assert far["obj_8"]["add_recall"] == 0.0 and far["mean"]["recall_5deg5cm"] == 100.0
    assert far["obj_8"]["mean_add_mm"] == pytest.approx(12.0, abs=1e-6)
    # ADD-S lets points slide along the surface: below the 12 mm shift for the symmetric mug and brick
    assert far["obj_14"]["mean_add_mm"] < 12.0 and far["obj_21"]["mean_add_mm"] < 12.0


def test_rotation_error_reported_and_missing_estimates_count_as_failures(ycbv):
    ests = perturbed(ycbv, 10.0, np.zeros(3))[:2]  # nothing for the foam brick
    res = evaluate(ycbv, ests)
    s = summarize(res)
    assert s["obj_8"]["mean_rot_err_deg"] == pytest.approx(10.0, abs=1e-6)
    assert s["obj_21"]["found"] == 0 and s["obj_21"]["add_recall"] == 0.0
    assert math.isnan(s["obj_21"]["mean_rot_err_deg"])
    assert s["mean"]["instances"] == 3 and s["mean"]["found"] == 2
    table = format_table(s)
    assert table.splitlines()[0].split()[-1] == "mean"  # objects as columns, mean last


def test_symmetric_object_uses_adds(ycbv):
    res = {r.obj_id: r for r in evaluate(ycbv, perturbed(ycbv, 20.0, np.zeros(3)))}
    assert res[21].symmetric and not res[8].symmetric


def test_eval_cli_prints_and_writes_table(tmp_path):
    from poserefine.io.bop import BopDataset

    ycbv = BopDataset(YCBV)
    path = tmp_path / "res.csv"
    write_results_csv(path, perturbed(ycbv, 0.0, np.array([0.0, 0.0, 0.013])))  # > 0.1 x every diameter
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(path), "--split", "test"])
    assert out.exit_code == 0, out.output
    assert "ADD(-S) recall [%]" in out.output and "mean" in out.output
    assert "ADD-S objects: [14, 21]" in out.output
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(path), "--symmetric", "none"])
    assert out.exit_code == 0, out.output
    assert "ADD-S objects: none" in out.output
    md = (tmp_path / "res_eval.md").read_text()
    assert "| ADD(-S) recall [%] | 0.0 | 0.0 | 0.0 | 0.0 |" in md
    assert (tmp_path / "res_eval.csv").read_text().startswith("metric,obj_8,obj_14,obj_21,mean")
    assert len((tmp_path / "res_errors.csv").read_text().splitlines()) == 4


def test_eval_cli_reports_bad_input_in_one_line(tmp_path):
    (tmp_path / "r.csv").write_text("nonsense\n")
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(tmp_path / "r.csv")])
    assert out.exit_code == 2
    assert "r.csv: first line must be the header" in out.output
