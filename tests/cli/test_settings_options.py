"""Each setting has one owner (issue 28 item 2): every command option named like a field of a settings dataclass
(found by walking the library, not listed here) has that field's default, choices or range; a range is enforced
when the arguments are parsed (exit 2 naming the option); and each text form reads back what it writes."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil

import click
import click.core
import pytest
from click.testing import CliRunner

import poserefine
from poserefine.cli.main import cli
from poserefine.cli.finetune_cmd import REFINE_PREFIX
from poserefine.cli.options import FormType, JoinedNumbers, option_flag
from poserefine.settings import NO_TOKEN, default_of, has_setting, help_text, setting_of

# options named like a settings field that mean something else, and why
NOT_THE_SETTING = {
    ("batch", "--max-per-object"): "plan_batch's cap on the estimates refined, not the detector's DetectionSettings",
    ("batch", "--masks"): "auto, which the command resolves (default_masks); study's --masks is StudyConfig's",
    ("render", "--width"): "the frame's size (required), not the synthetic camera's",
    ("render", "--height"): "the frame's size (required), not the synthetic camera's",
}
PREFIXES = ("", REFINE_PREFIX)  # how the CLI prefixes a group of options (finetune's --refine-*)
_UNSET = getattr(click.core, "UNSET", None)  # click 8.2+: an option without a default


def _settings_fields() -> list[tuple[type, str]]:
    """(class, field) of every field declared with ``setting`` in a dataclass of the library."""
    modules = [importlib.import_module(m.name) for m in pkgutil.walk_packages(poserefine.__path__, "poserefine.")]
    classes = {obj for m in modules for obj in vars(m).values()
               if isinstance(obj, type) and dataclasses.is_dataclass(obj)}
    return [(cls, f.name) for cls in sorted(classes, key=lambda c: c.__qualname__) for f in dataclasses.fields(cls)
            if has_setting(cls, f.name)]


FIELDS = _settings_fields()


def _candidates(param: click.Option) -> list[tuple[type, str]]:
    """The settings fields ``param`` may be built from: its flag and name are the field's, maybe prefixed
    (``--refine-iters``, ``refine_iters``)."""
    flag = param.opts[0][2:]
    return [(cls, n) for cls, n in FIELDS for prefix in PREFIXES
            if flag == prefix + option_flag(cls, n) and param.name == prefix.replace("-", "_") + n]


def _expected_default(cls: type, name: str):
    spec, default = setting_of(cls, name), default_of(cls, name)
    if spec.form is not None:
        return None if default is None else spec.form.format(default)
    return spec.token(default)


def _type_matches(param: click.Option, cls: type, name: str) -> bool:
    spec, t = setting_of(cls, name), param.type
    if spec.names is not None:
        return isinstance(t, click.Choice) and list(t.choices) == list(spec.names)
    if spec.form is not None:
        return isinstance(t, FormType) and t.form is spec.form
    if (spec.min, spec.max) != (None, None) and spec.none_as is NO_TOKEN:
        return isinstance(t, (click.IntRange, click.FloatRange)) and (t.min, t.max, t.min_open) == \
            (spec.min, spec.max, spec.min_open)
    return True


def _options():
    """(command name, option, its candidate fields) of every option of every command with a candidate."""
    ctx = click.Context(cli)
    for name in cli.list_commands(ctx):
        for param in cli.get_command(ctx, name).params:
            if isinstance(param, click.Option) and (name, param.opts[0]) not in NOT_THE_SETTING:
                fields = _candidates(param)
                if fields:
                    yield name, param, fields


OPTIONS = list(_options())


def _matching_fields(param: click.Option, fields: list) -> list[tuple[type, str]]:
    """The fields among ``fields`` whose default and choices or range ``param`` has."""
    default = None if param.default is _UNSET else param.default
    return [(cls, n) for cls, n in fields if default == _expected_default(cls, n) and _type_matches(param, cls, n)]


def test_every_option_named_like_a_setting_is_built_from_it():
    assert len(FIELDS) > 80 and len(OPTIONS) > 120  # the walk found the settings, and the commands use them
    wrong = [f"{cmd} {param.opts[0]}: default {param.default!r}, type {param.type!r}; fields "
             + ", ".join(f"{c.__qualname__}.{n} ({_expected_default(c, n)!r})" for c, n in fields)
             for cmd, param, fields in OPTIONS if not _matching_fields(param, fields)]
    assert not wrong, "\n".join(wrong)


def test_the_help_of_an_option_is_its_fields():
    """The field's help (with its defaults filled in) is the option's, after a command's prefix and before its note;
    only the options whose help the command words itself and the prefixed refiner options (whose help names the
    prefixed flags) differ."""
    own = {("train", "--split"): "the training split: the one synth writes",
           ("demo", "--iters"): "the demo's refinement stops once converged",
           ("refine", "--depth-scale"): "the frame's: from --camera, else 1 (not a plain folder's)",
           ("refine", "--decimate"): "still written in cli/refine_cmd.py (its help says 'the mesh')"}
    for cmd, param, fields in OPTIONS:
        if (cmd, param.opts[0]) not in own and not param.name.startswith(REFINE_PREFIX.replace("-", "_")):
            assert any(help_text(c, n) in param.help for c, n in _matching_fields(param, fields)), (cmd, param.opts[0])


RANGES = [(cmd, param, field) for cmd, param, fields in OPTIONS for field in _matching_fields(param, fields)[:1]
          if setting_of(*field).none_as is NO_TOKEN and (setting_of(*field).min, setting_of(*field).max) != (None, None)]


def _outside(cls: type, name: str, number: type) -> str:
    spec = setting_of(cls, name)
    if spec.min is not None:
        return str(number(spec.min) if spec.min_open else number(spec.min) - (1 if number is int else 0.5))
    return str(number(spec.max) + 1)


@pytest.mark.parametrize("cmd, param, field", RANGES, ids=[f"{c}{p.opts[0]}" for c, p, _ in RANGES])
def test_a_range_is_enforced_when_the_arguments_are_parsed(cmd, param, field):
    number = int if isinstance(param.type, click.IntRange) else float
    res = CliRunner().invoke(cli, [cmd, param.opts[0], _outside(*field, number)])
    assert res.exit_code == 2 and f"Invalid value for '{param.opts[0]}'" in res.output, res.output


def test_the_ranges_cover_every_command_that_has_one():
    assert {c for c, _, _ in RANGES} >= {"refine", "batch", "study", "synth", "train", "finetune", "predict", "demo"}


@pytest.mark.parametrize("cls, name", [(c, n) for c, n in FIELDS if setting_of(c, n).form is not None],
                         ids=lambda v: v if isinstance(v, str) else v.__qualname__)
def test_a_text_form_reads_back_what_it_writes(cls, name):
    form, default = setting_of(cls, name).form, default_of(cls, name)
    if default is not None:
        assert form.parse(form.format(default)) == default


@pytest.mark.parametrize("args, message", [
    (["synth", "--distance", "1,0.5"], "Invalid value for '--distance': expected lo,hi with lo <= hi, got '1,0.5'"),
    (["synth", "--objects-per-image", "2,x"], "Invalid value for '--objects-per-image': expected lo,hi numbers"),
    (["synth", "--light", "sunny"], "Invalid value for '--light': unknown preset 'sunny'"),
    (["synth", "--depth-noise", "kinect,foo=1"], "Invalid value for '--depth-noise': unknown key 'foo'"),
    (["train", "--image-size", "20x20"], "Invalid value for '--image-size': images must be at least 32x32"),
    (["train", "--image-size", "320"], "Invalid value for '--image-size': expected WxH like 320x240"),
    (["study", "--perturb", "15"], "Invalid value for '--perturb': expected 2 comma-separated numbers"),
    (["study", "--perturb", "15,-1"], "Invalid value for '--perturb': -1.0 is not in the range x>=0"),
])
def test_a_bad_text_exits_2_naming_the_option(args, message):
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and message in res.output, res.output


def test_one_option_for_two_fields():
    from poserefine.runs.study import StudyConfig

    param = next(p for p in cli.commands["study"].params if p.name == "perturb")
    assert isinstance(param.type, JoinedNumbers)
    assert param.default == f"{StudyConfig.perturb_rot_deg:g},{StudyConfig.perturb_trans_mm:g}" == "15,20"
    assert param.type.convert("10,5", param, None) == (10.0, 5.0)
    assert f"z weighted {StudyConfig.perturb_z_weight:g}x" in param.help
