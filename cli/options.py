"""Options built from the settings dataclasses (:mod:`poserefine.settings`): an option's flag, default, choices or
range and help are its field's, so none of them is written here; and the refinement loop's options (refine, batch,
study, finetune's ``--refine-*``), read back into a :class:`RefineConfig` by :func:`config_from_options`."""

from __future__ import annotations

import dataclasses
import functools
import re
from pathlib import Path

import click

from poserefine.losses import LOSS_TERMS, LossWeights
from poserefine.refine import RefineConfig
from poserefine.errors import InputError
from poserefine.settings import NO_TOKEN, Setting, TextForm, default_of, has_setting, help_text, setting_of

from .common import DEVICE


class NumberOrNone(click.ParamType):
    """A number in a setting's range, or its word for None (``--geom-extent``: diameters, or ``none``)."""

    def __init__(self, spec: Setting):
        self.spec = spec
        self.name = f"{spec.unit}|{spec.none_as}"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        if str(value).strip().lower() == self.spec.none_as:
            return None
        try:
            number = float(value)
        except ValueError:
            self.fail(f"expected a number of {self.spec.unit} or {self.spec.none_as!r}, got {value!r}", param, ctx)
        low = self.spec.min
        if low is not None and not (number > low if self.spec.min_open else number >= low):
            bound = "positive" if low == 0 and self.spec.min_open else f"{'above' if self.spec.min_open else 'at least'} {low:g}"
            self.fail(f"must be {bound} or {self.spec.none_as!r}, got {value!r}", param, ctx)
        return number


def _option_type(spec: Setting, default):
    """The click type of a setting: a choice, a number or its word for None, a range (which accepts a numeric
    ``none_as`` below it: values in between are the dataclass's to refuse), or None (click's, from the default)."""
    if spec.names is not None:
        return click.Choice(list(spec.names))
    if isinstance(spec.none_as, str):
        return NumberOrNone(spec)
    if spec.min is None and spec.max is None:
        return None
    numeric_none = spec.none_as if isinstance(spec.none_as, (int, float)) and not isinstance(spec.none_as, bool) else None
    low = spec.min if numeric_none is None else numeric_none
    open_low = spec.min_open and numeric_none is None
    if isinstance(default, int) and not isinstance(default, float):
        return click.IntRange(min=low, max=spec.max, min_open=open_low)
    return click.FloatRange(min=low, max=spec.max, min_open=open_low)


def option_flag(cls: type, name: str) -> str:
    """The flag of the field ``name`` of ``cls``, without dashes in front (``coarse-size``)."""
    return setting_of(cls, name).option or name.replace("_", "-")


def setting_option(cls: type, name: str, prefix: str = "", help_prefix: str = "", rename: dict | None = None,
                   **overrides):
    """A click option for the field ``name`` of the settings dataclass ``cls``: ``--<prefix><flag>``, parameter
    ``<prefix>_<name>``, its default (shown), choices or range and help (``help_prefix`` first; the flags named in
    ``rename`` replaced, for prefixed groups); ``overrides``: click's keywords where the CLI needs its own (a type
    such as the device's)."""
    spec = setting_of(cls, name)
    default = default_of(cls, name)
    text = help_text(cls, name)
    for old, new in (rename or {}).items():
        text = re.sub(rf"--{re.escape(old)}\b", f"--{new}", text)
    kw = {"default": spec.token(default), "show_default": True, "help": help_prefix + text}
    option_type = _option_type(spec, default)
    if option_type is not None:
        kw["type"] = option_type
    kw.update(overrides)
    return click.option(f"--{prefix}{option_flag(cls, name)}", f"{prefix.replace('-', '_')}{name}", **kw)


def _apply(options: list, fn):
    for option in reversed(options):
        fn = option(fn)
    return fn


# options that are not a field: the loss terms (RefineConfig.weights) and AlexNet's weights (the Refiner's)
WEIGHT_OPTIONS = {
    "disable": dict(multiple=True, type=click.Choice(LOSS_TERMS), help="Switch a loss term off (repeatable)."),
    "only": dict(multiple=True, type=click.Choice(LOSS_TERMS), help="Use only these loss terms (repeatable)."),
}
ALEXNET_OPTION = dict(type=click.Path(path_type=Path), help="ImageNet AlexNet state dict for the perceptual term.")
# the refinement loop's options in --help order: RefineConfig's fields and the two above
REFINE_OPTIONS = ("iters", "schedule", "coarse_crop_size", "fine_step", "hypotheses", "turn_margin", "seed", "optimizer",
                  "disable", "only", "aggregate", "objective", "occlusion_tolerance", "appearance", "geom_extent",
                  "alexnet_weights", "perceptual_size", "device")
REFINE_FIELDS = tuple(n for n in REFINE_OPTIONS if n not in WEIGHT_OPTIONS and n != "alexnet_weights")
_TYPES = {"device": DEVICE}  # the CLI's own types (the device's lists what torch can use)


def weight_options(prefix: str = "", help_prefix: str = "") -> list:
    """``--disable`` and ``--only`` (prefixed), read back with :func:`weights_from_options`."""
    return [click.option(f"--{prefix}{name}", **{**kw, "help": help_prefix + kw["help"]})
            for name, kw in WEIGHT_OPTIONS.items()]


def loss_term_options(fn):
    """A decorator adding :func:`weight_options`."""
    return _apply(weight_options(), fn)


def alexnet_option(prefix: str = "", help_prefix: str = ""):
    return click.option(f"--{prefix}alexnet-weights", **{**ALEXNET_OPTION, "help": help_prefix + ALEXNET_OPTION["help"]})


def _refine_option_list(prefix: str = "", exclude: tuple[str, ...] = (), help_prefix: str = "") -> list:
    """The refinement loop's options (``--<prefix><flag>``, parameters ``<prefix>_<name>``), but the ``exclude``d
    names; ``help_prefix`` starts every help text, which names the options by their (prefixed) flags."""
    flags = {n: option_flag(RefineConfig, n) for n in REFINE_FIELDS}
    rename = {flag: prefix + flag for flag in [*flags.values(), *WEIGHT_OPTIONS, "alexnet-weights"]} if prefix else None
    weights = dict(zip(WEIGHT_OPTIONS, weight_options(prefix, help_prefix)))
    options = []
    for name in REFINE_OPTIONS:
        if name in exclude:
            continue
        if name in weights:
            options.append(weights[name])
        elif name == "alexnet_weights":
            options.append(alexnet_option(prefix, help_prefix))
        else:
            extra = {"type": _TYPES[name]} if name in _TYPES else {}
            options.append(setting_option(RefineConfig, name, prefix, help_prefix, rename, **extra))
    return options


def refine_options(fn):
    """The refinement loop's options: iterations, schedule, starts, seed, optimiser, loss terms, silhouette,
    objective, appearance, geometric extent, perceptual size, device; read them back with
    :func:`config_from_options`."""
    return _apply(_refine_option_list(), fn)


def prefixed_refine_options(prefix: str, exclude: tuple[str, ...], help_prefix: str):
    """A decorator adding the refinement loop's options as ``--<prefix><flag>`` (e.g. ``--refine-iters`` for a command
    whose own ``--iters`` means something else), but the ``exclude``d ones (by name: ``"alexnet_weights"``); read
    them back with :func:`prefixed_values`."""
    return functools.partial(_apply, _refine_option_list(prefix, exclude, help_prefix))


def prefixed_values(prefix: str, params: dict) -> dict:
    """The values of the :func:`prefixed_refine_options` among a command's ``params``, by their unprefixed names."""
    key = prefix.replace("-", "_")
    return {k[len(key):]: v for k, v in params.items() if k.startswith(key)}


def weights_from_options(disable: tuple[str, ...], only: tuple[str, ...]) -> LossWeights:
    w = LossWeights()
    if only:
        w = w.only(*only)
    return w.without(*disable) if disable else w


def config_from_options(values: dict) -> RefineConfig:
    """The :class:`RefineConfig` of the refinement loop's option values (a command's parameters by name; any other
    is ignored, a missing field keeps its default)."""
    fields = {n: setting_of(RefineConfig, n).value(values[n]) for n in REFINE_FIELDS if n in values}
    return RefineConfig(**fields, weights=weights_from_options(values.get("disable", ()), values.get("only", ())))


def settings_values(cls: type, values: dict) -> dict:
    """The values of ``cls``'s options among a command's ``values``, as its fields' values by name."""
    return {n: setting_of(cls, n).value(v) for n, v in values.items() if has_setting(cls, n)}


# ---------------------------------------------------------------------------------------------------------------
# Any setting as an option: flags, numbers whose default is None, text forms, and several fields in one option
# ---------------------------------------------------------------------------------------------------------------
class FormType(click.ParamType):
    """A setting a user writes as text (:class:`poserefine.settings.TextForm`: ``lo,hi``, ``WxH``, a preset with
    overrides), parsed while the arguments are, so that a bad one exits 2 naming the option before anything loads."""

    def __init__(self, form: TextForm):
        self.form = form
        self.name = form.metavar

    def get_metavar(self, param, ctx=None) -> str:
        return self.form.metavar  # as the form writes it (click's would be upper case: WXH)

    def convert(self, value, param, ctx):
        if not isinstance(value, str):  # already the field's value
            return value
        try:
            return self.form.parse(value)
        except InputError as exc:
            self.fail(exc.problem, param, ctx)
        except ValueError as exc:
            self.fail(str(exc), param, ctx)


def _field_type(cls: type, name: str) -> type:
    """``int`` or ``float``: the number type of the field ``name`` (from its annotation, ``int | None``)."""
    annotation = str(next(f.type for f in dataclasses.fields(cls) if f.name == name))
    return int if re.search(r"\bint\b", annotation) else float


def field_option(cls: type, name: str, prefix: str = "", help_prefix: str = "", note: str = "", **overrides):
    """:func:`setting_option` for any field of a settings dataclass: also a flag for a bool, the range of a number
    whose default is None (None: not given), and a :class:`TextForm`'s text (its default as the form writes it);
    ``note`` ends the help with what the option means in this command."""
    spec, default = setting_of(cls, name), default_of(cls, name)
    kw = {}
    if spec.form is not None:
        kw = {"type": FormType(spec.form), "default": None if default is None else spec.form.format(default)}
    elif isinstance(default, bool):
        kw = {"is_flag": True}
    elif default is None and spec.names is None and spec.none_as is NO_TOKEN and (spec.min, spec.max) != (None, None):
        kw = {"type": _option_type(spec, _field_type(cls, name)())}  # the range of an int or of a float
    if note:
        kw["help"] = f"{help_prefix}{help_text(cls, name)} {note}"
    return setting_option(cls, name, prefix, help_prefix, **{**kw, **overrides})


def field_options(cls: type, *names: str, **types):
    """A decorator adding the :func:`field_option` of the fields ``names`` of ``cls`` (in that order); ``types``: the
    CLI's own type of a field, by name."""
    return functools.partial(_apply, [field_option(cls, n, **({"type": types[n]} if n in types else {}))
                                      for n in names])


class JoinedNumbers(click.ParamType):
    """Numbers separated by commas, one per field of a settings dataclass, each in its field's range
    (``--perturb 15,20``: :func:`joined_option`)."""

    def __init__(self, cls: type, names: tuple[str, ...], metavar: str):
        self.types = [_option_type(setting_of(cls, n), default_of(cls, n)) or click.FLOAT for n in names]
        self.name = metavar

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):  # already the fields' values
            return value
        parts = str(value).split(",")
        if len(parts) != len(self.types):
            self.fail(f"expected {len(self.types)} comma-separated numbers ({self.name}), got {value!r}", param, ctx)
        return tuple(t.convert(p.strip(), param, ctx) for t, p in zip(self.types, parts))


def joined_option(cls: type, names: tuple[str, ...], flag: str, metavar: str):
    """One option ``--<flag>`` for the number fields ``names`` of ``cls``, given as ``a,b`` (``metavar`` names the
    parts, ``ROT_DEG,TRANS_MM``): the fields' defaults, ranges and help (each after its part's name); its value is
    the tuple of the fields' values."""
    parts = metavar.split(",")
    text = " ".join(f"{part}: {help_text(cls, n)}" for part, n in zip(parts, names))
    default = ",".join(f"{setting_of(cls, n).token(default_of(cls, n)):g}" for n in names)
    return click.option(f"--{flag}", flag.replace("-", "_"), type=JoinedNumbers(cls, names, metavar), default=default,
                        show_default=True, help=text)


def device_option():
    """``--device`` of the commands that are not training runs (``train`` and ``finetune`` take
    :class:`poserefine.train.runtime.RunConfig`'s): the refiner's setting, checked while the arguments are parsed."""
    return setting_option(RefineConfig, "device", type=DEVICE)


def symmetric_option(note: str = ""):
    """``--symmetric`` of eval, batch and study: the spec of :func:`poserefine.io.bop.parse_symmetric_spec` (auto:
    from the dataset's folder name); ``note`` ends the help."""
    return click.option("--symmetric", default="auto", show_default=True,
                        help="ADD-S objects: ids (13,21), a bop_toolkit dataset name (ycbv, lm, lmo), 'none', or 'auto' "
                             "(dataset name from the root folder's name). models_info symmetries always count."
                             + (f" {note}" if note else ""))