import json
import math
from pathlib import Path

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


def test_eval_cli_bop19_prints_and_writes_the_average_recalls(tmp_path):
    from poserefine.io.bop import BopDataset

    path = tmp_path / "res.csv"
    write_results_csv(path, perturbed(BopDataset(YCBV), 0.0, np.array([0.01, 0.0, 0.0])))
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(path), "--metrics", "bop19"])
    assert out.exit_code == 0, out.output
    assert "ADD(-S) recall [%]" in out.output  # the existing table stays
    ar_table = out.output[out.output.index("BOP19 average recall"):]
    header = ar_table.splitlines()[1].split()
    assert header[-2:] == ["mean", "all"] and "AR_VSD [%]" in ar_table
    assert "note: targets: instances with visib_fract >= 0.1" in ar_table
    rows = {r.split(",")[0]: r.split(",")[1:] for r in (tmp_path / "res_eval.csv").read_text().splitlines()}
    assert rows["metric"] == ["obj_8", "obj_14", "obj_21", "mean", "all"]
    # 1 cm: MSSD below 0.1..0.5 of every diameter (90 %), ADD(-S) below 0.1 d, all in percent like add_recall
    assert [float(v) for v in rows["ar_mssd"]] == pytest.approx([90.0] * 5)
    assert [float(v) for v in rows["add_recall"]] == [100.0] * 5
    ar, parts = [float(v) for v in rows["ar"]], [[float(v) for v in rows[k]] for k in ("ar_vsd", "ar_mssd", "ar_mspd")]
    assert ar == pytest.approx(list(np.mean(parts, 0)))
    assert rows["targets"] == ["1.0", "1.0", "1.0", "3.0", "3.0"]
    assert "| AR [%] |" in (tmp_path / "res_eval.md").read_text()
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(path)])  # without it: no AR rows
    assert "BOP19" not in out.output and "ar_vsd" not in (tmp_path / "res_eval.csv").read_text()


def test_eval_cli_reports_bad_input_in_one_line(tmp_path):
    (tmp_path / "r.csv").write_text("nonsense\n")
    out = CliRunner().invoke(cli, ["eval", str(YCBV), str(tmp_path / "r.csv")])
    assert out.exit_code == 2
    assert "r.csv: first line must be the header" in out.output


# A regular N-gon prism: two rings of N vertices (radius RING_R, at z = +-RING_H) joined by a triangle band, in mm as
# BOP stores models. Its vertex set maps onto itself under a turn of 2 pi / N about z.
RING_N, RING_R, RING_H = 36, 40.0, 30.0  # vertices per ring, radius mm, half height mm


def _prism_dataset(root: Path, R_g: np.ndarray, t_g_mm: np.ndarray) -> None:
    """A BOP dataset with the prism as object 1 (a continuous symmetry about z in models_info: ADD-S) and as object 2
    (no symmetry: ADD), both at the pose ``(R_g, t_g_mm)`` in image 1 of scene 1."""
    import trimesh

    phi = 2 * np.pi * np.arange(RING_N) / RING_N
    ring = np.stack([RING_R * np.cos(phi), RING_R * np.sin(phi)], 1)
    verts = np.concatenate([np.c_[ring, np.full(RING_N, RING_H)], np.c_[ring, np.full(RING_N, -RING_H)]])
    i, j = np.arange(RING_N), (np.arange(RING_N) + 1) % RING_N
    faces = np.concatenate([np.stack([i, j, i + RING_N], 1), np.stack([j, j + RING_N, i + RING_N], 1)])
    models = root / "models"
    models.mkdir(parents=True)
    for obj_id in (1, 2):
        trimesh.Trimesh(verts, faces, process=False).export(models / f"obj_{obj_id:06d}.ply")
    diameter = 2 * math.hypot(RING_R, RING_H)
    info = {"1": {"diameter": diameter, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
            "2": {"diameter": diameter}}
    (models / "models_info.json").write_text(json.dumps(info))
    scene = root / "test" / "000001"
    scene.mkdir(parents=True)
    (scene / "scene_camera.json").write_text(json.dumps({"1": {"cam_K": [600, 0, 320, 0, 600, 240, 0, 0, 1]}}))
    gt = [{"cam_R_m2c": R_g.reshape(-1).tolist(), "cam_t_m2c": t_g_mm.tolist(), "obj_id": k} for k in (1, 2)]
    (scene / "scene_gt.json").write_text(json.dumps({"1": gt}))


def _about_z(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


STEP = 2 * math.pi / RING_N  # the prism's symmetry angle
RING_R_M = RING_R * 1e-3  # metres
# (name, model-frame turn about z, model-frame shift mm, ADD m, ADD-S m): a point at radius r turned by a moves the
# chord 2 r sin(a / 2); the nearest vertex of the turned set is in the same ring (the other is 2 h = 60 mm away), the
# fraction f of a step from the nearest turned copy: 2 r sin(pi min(f, 1 - f) / N). A shift d along the axis moves
# every point by d, and d < h keeps each point's nearest neighbour its own copy: ADD = ADD-S = d.
PRISM_CASES = [
    ("3 symmetry steps", 3 * STEP, 0.0, 2 * RING_R_M * math.sin(1.5 * STEP), 0.0),
    ("3.25 steps", 3.25 * STEP, 0.0, 2 * RING_R_M * math.sin(1.625 * STEP),
     2 * RING_R_M * math.sin(math.pi * 0.25 / RING_N)),
    ("0.7 steps", 0.7 * STEP, 0.0, 2 * RING_R_M * math.sin(0.35 * STEP),
     2 * RING_R_M * math.sin(math.pi * 0.3 / RING_N)),
    ("5 mm along the axis", 0.0, 5.0, 5e-3, 5e-3),
    ("2 steps and 5 mm along the axis", 2 * STEP, 5.0, math.hypot(5e-3, 2 * RING_R_M * math.sin(STEP)), 5e-3),
]


@pytest.mark.parametrize("name,turn,shift_mm,add,adds", PRISM_CASES, ids=[c[0] for c in PRISM_CASES])
def test_add_and_adds_values_match_the_analytic_prism(tmp_path, name, turn, shift_mm, add, adds):
    """The ADD and ADD-S values of :mod:`poserefine.eval.metrics` and of :func:`evaluate` (object 1 symmetric by
    models_info: ADD-S; object 2: ADD) equal the hand-computed ones for poses that turn the prism about its axis
    and shift it along it."""
    from poserefine.eval import metrics as M
    from poserefine.io.bop import BopDataset

    R_g = Rotation.from_rotvec([0.4, -0.9, 0.3]).as_matrix()
    t_g = np.array([0.02, -0.01, 0.6])
    _prism_dataset(tmp_path, R_g, t_g * 1e3)
    ds = BopDataset(tmp_path)
    # the estimate moves the model in its own frame: x -> Rz(turn) x + (0, 0, shift)
    R_e = R_g @ _about_z(turn)
    t_e = t_g + R_g @ np.array([0.0, 0.0, shift_mm * 1e-3])
    pts = ds.mesh(1).vertices.astype(np.float64)
    assert len(pts) == 2 * RING_N
    # Mesh holds float32 vertices (1e-7 relative, a few nm here): the values agree to that, no more
    exact = lambda value: pytest.approx(value, rel=1e-6, abs=1e-8)  # noqa: E731
    assert M.add_error(R_e, t_e, R_g, t_g, pts) == exact(add)
    assert M.adds_error(R_e, t_e, R_g, t_g, pts) == exact(adds)
    assert M.add_or_adds_error(R_e, t_e, R_g, t_g, pts, symmetric=True) == exact(adds)
    assert M.add_or_adds_error(R_e, t_e, R_g, t_g, pts, symmetric=False) == exact(add)

    ests = [PoseEstimate(1, 1, k, Pose(R_e, t_e)) for k in (1, 2)]
    res = {r.obj_id: r for r in evaluate(ds, ests)}
    assert res[1].symmetric and not res[2].symmetric
    assert res[1].add == exact(adds) and res[2].add == exact(add)
    s = summarize(list(res.values()))
    assert s["obj_1"]["mean_add_mm"] == pytest.approx(1e3 * adds, rel=1e-6, abs=1e-5)
    assert s["obj_2"]["mean_add_mm"] == pytest.approx(1e3 * add, rel=1e-6, abs=1e-5)
    # the verdicts follow the values: 0.1 x the 100 mm diameter; the turns of 2 or more steps (ADD 14.8-22.4 mm)
    # fail ADD and pass ADD-S
    assert res[1].diameter == pytest.approx(0.1)
    assert res[1].correct_add == (adds < 0.01) and res[2].correct_add == (add < 0.01)


def test_parse_metrics_keeps_the_add_table():
    from poserefine.errors import InputError
    from poserefine.eval.evaluation import parse_metrics

    assert parse_metrics("bop19") == ("add", "bop19") and parse_metrics(None) == ("add",)
    assert parse_metrics(" BOP19 , add") == ("add", "bop19")
    with pytest.raises(InputError) as err:
        parse_metrics("ar")
    assert err.value.source == "--metrics"
