"""Run fingerprints across versions: settings fingerprint as the code before they moved into poserefine/settings.py
did (git 512b9c3), a batch run that code wrote resumes, and a changed option is refused with the same message; the
settings' metadata and the CLI options built from it."""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from poserefine.cli.main import cli
from poserefine.errors import InputError
from poserefine.losses import LossWeights  # noqa: F401 (the recorded settings name it)
from poserefine.refine import RefineConfig, StepSchedule  # noqa: F401
from poserefine.refine.config import ComparisonSettings
from poserefine.runs.batch import BatchSettings, DatasetSpec  # noqa: F401
from poserefine.settings import compare_fingerprints, fingerprint, settings_differences, setting_of
from poserefine.train.finetune import FinetuneConfig
from tests.conftest import REPO

FIXTURES = Path(__file__).parent / "fixtures"


def test_settings_fingerprint_as_before_they_moved():
    """29 settings (defaults, each option added since version 1 on and off, values that have no effect, other
    datasets): the fingerprints git 512b9c3 computed (``fingerprints_512b9c3.json``, written by that commit's
    ``BatchSettings.fingerprint``), given the occlusion tolerance (a tenth of the diameter), the turn margin (none) and
    the full-size stage's steps (the optimizer's) of then; with today's (issues 29 and 31) the occlusion-aware ones
    differ in the first, those with turned starts in the second, those with a coarse stage in the third."""
    cases = json.loads((FIXTURES / "fingerprints_512b9c3.json").read_text())
    assert len(cases) == 29
    then = {"RefineConfig": functools.partial(RefineConfig, occlusion_tolerance=None, turn_margin=0.0,
                                              fine_step="optimizer")}
    for case in cases:
        settings = eval(case["settings"], globals(), then)  # noqa: S307 (the fixture's own expressions)
        assert settings.fingerprint() == case["fingerprint"], case["settings"]
        compare_fingerprints(case["fingerprint"], settings.fingerprint(), "out_dir", "a run", "")  # does not raise
        today = eval(case["settings"])  # noqa: S307
        changed = [] if "objective='paper'" in case["settings"] else ["config.occlusion_tolerance: None -> 0.005"]
        if today.config.coarse_size_used:  # the second-order steps follow a coarse stage
            changed.insert(0, "config.fine_step: None -> gauss_newton")
        if today.config.hypotheses > 2:  # the turn margin matters only where there are turned starts
            changed.append("config.turn_margin: None -> 0.2")
        assert settings_differences(case["fingerprint"], today.fingerprint()) == changed, case["settings"]


def _batch(out: Path, *extra: str) -> list[str]:
    init = out / "init_poses.csv"
    return ["batch", "samples/ycbv-real", "--init", str(init), "--iters", "20", "--limit", "2", *extra, "--out", str(out)]


def test_a_run_written_before_the_settings_moved_resumes_and_refuses_changed_options(tmp_path, monkeypatch):
    """``batch_run_512b9c3``: ``poserefine batch samples/ycbv-real --init init_poses.csv --iters 20 --limit 2`` as git
    512b9c3 wrote it (its batch.json and two instance records). The same command with the occlusion tolerance and
    the turn margin of then resumes it (the CLI's other defaults fingerprint as they did); today's defaults of those
    two (issue 31) and a changed option are refused, naming the setting, in the message of then."""
    monkeypatch.chdir(REPO)  # the run names its dataset samples/ycbv-real
    out = tmp_path / "run"
    shutil.copytree(FIXTURES / "batch_run_512b9c3", out)
    runner = CliRunner()
    today = runner.invoke(cli, _batch(out))
    assert today.exit_code == 2, today.output
    assert ("(config.fine_step: None -> gauss_newton, config.occlusion_tolerance: None -> 0.005, config.turn_margin: "
            "None -> 0.2 differ)" in today.output), today.output
    then = ["--occlusion-tolerance", "diameter", "--turn-margin", "0", "--fine-step", "optimizer"]
    res = runner.invoke(cli, _batch(out, *then))
    assert res.exit_code == 0, res.output
    assert "2 instances: 2 already done, 0 refined now" in res.output
    # the messages git 512b9c3 gives on this run
    for extra, diff in ((["--iters", "21"], "config.iters: 20 -> 21"),
                        (["--schedule", "constant"], "config.coarse_crop_size: 128 -> None, config.coarse_perceptual: "
                                                     "False -> None, config.schedule: {} -> None"),
                        (["--hypotheses", "1"], "config.hypotheses: 4 -> None"),
                        (["--geom-extent", "1.0"], "config.geom_extent: None -> 1.0"),
                        (["--disable", "perceptual"], "config.coarse_perceptual: False -> None, config.perceptual_size: "
                                                      "64 -> None, config.weights.perceptual: 0.15 -> 0.0")):
        other = runner.invoke(cli, _batch(out, *then, *extra))  # a repeated --iters: the last one counts
        assert other.exit_code == 2, other.output
        assert (f"error: --out: {out} holds a run with other settings ({diff} differ); use another output folder, or "
                f"overwrite it to start over") in other.output


def test_compare_fingerprints_names_each_setting_and_caps_the_list():
    old = {"batch": {"config": {"iters": 30, "schedule": {}}, "decimate": None}, "teacher": {"a": 1}}
    new = {"batch": {"config": {"iters": 20}, "decimate": 500}, "teacher": {"a": 1}}
    assert settings_differences(old, new) == ["batch.config.iters: 30 -> 20", "batch.config.schedule: {} -> None",
                                              "batch.decimate: None -> 500"]
    compare_fingerprints(old, json.loads(json.dumps(old)), "x", "holds", "fix it")
    with pytest.raises(InputError, match=r"^x: holds with other settings \(batch\.config\.iters: 30 -> 20 and 2 more "
                                         r"differ\); fix it$"):
        compare_fingerprints(old, new, "x", "holds", "fix it", max_shown=1)


def test_refine_and_finetune_share_the_comparison_settings():
    """One declaration of the window, objective and weights; fine-tuning's own defaults for three of them; the
    public keywords of both."""
    shared = {f.name for f in ComparisonSettings.__dataclass_fields__.values()}
    assert shared == {"crop_size", "crop_scale", "weights", "geom_max_points", "geom_extent", "aggregate", "objective",
                      "occlusion_tolerance"}
    assert issubclass(RefineConfig, ComparisonSettings) and issubclass(FinetuneConfig, ComparisonSettings)
    r, f = RefineConfig(crop_size=192, geom_extent=0.5), FinetuneConfig(crop_size=192, objective="unbiased")
    assert (r.crop_size, r.geom_extent, r.objective, r.geom_max_points) == (192, 0.5, "unbiased", 2000)
    assert (f.crop_size, f.geom_extent, f.objective, f.geom_max_points) == (192, 1.0, "unbiased", 1000)
    assert FinetuneConfig().objective == "paper" and FinetuneConfig().silhouette_aggregate == "product"
    assert setting_of(FinetuneConfig, "geom_extent") == setting_of(RefineConfig, "geom_extent")
    assert RefineConfig(200, "radam_lookahead").optimizer == "radam_lookahead"  # its own fields keep their positions


def test_cli_options_are_the_settings_fields():
    """Each refinement option's default, choices or range and help come from RefineConfig's fields."""
    ctx = click.Context(cli.commands["refine"])
    params = {p.name: p for p in cli.commands["refine"].params}
    spec = setting_of(RefineConfig, "coarse_crop_size")
    coarse = params["coarse_crop_size"]
    assert coarse.opts == ["--coarse-size"] and coarse.default == RefineConfig.coarse_crop_size == 128
    assert coarse.type.min == spec.none_as == 0  # 0: no coarse window
    assert f"the {RefineConfig.crop_size} px window" in coarse.get_help_record(ctx)[1]
    assert params["schedule"].default == "converge" and params["geom_extent"].default == "none"
    assert list(params["objective"].type.choices) == list(setting_of(RefineConfig, "objective").choices)
    assert (params["hypotheses"].type.min, params["hypotheses"].type.max) == (1, setting_of(RefineConfig, "hypotheses").max)
    assert f"every {RefineConfig.prune_every} iterations" in params["hypotheses"].get_help_record(ctx)[1]
    # finetune's refiner options are prefixed, and so are the options their help names
    ft = {p.name: p for p in cli.commands["finetune"].params}
    help_text = ft["refine_iters"].get_help_record(click.Context(cli.commands["finetune"]))[1]
    assert "--refine-schedule converge" in help_text and ft["geom_extent"].default == 1.0
    with pytest.raises(InputError, match="hypotheses: must be 1..11, got 12"):
        RefineConfig(hypotheses=12)
    with pytest.raises(InputError, match="prune_every: must be at least 1, got 0"):
        RefineConfig(prune_every=0)


def test_fingerprint_leaves_out_what_does_not_change_results():
    base = fingerprint(BatchSettings(DatasetSpec("d"), RefineConfig()))
    assert fingerprint(BatchSettings(DatasetSpec("d"), RefineConfig(device="cuda"), alexnet_weights="a.pth")) == base
    assert "device" not in base["config"] and base["config"]["schedule"] == {}
    assert fingerprint(RefineConfig(schedule=StepSchedule(stop=False)))["schedule"] == {"stop": False}
