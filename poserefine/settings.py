"""Settings declared once: each field of a settings dataclass carries its default, the values a user may give and its
help (:func:`setting`), and the class carries its fingerprint's version history (:class:`FingerprintHistory`).

What is derived from them:

- the command-line options (``cli/options.py`` builds each click option from a field's :class:`Setting`: its flag,
  default, choices or range and help), and so ``docs/cli.md``, which is generated from ``--help``;
- the fingerprint of a run (:func:`fingerprint`): the settings that change results, as nested dicts of the settings
  dataclasses' fields. A run folder records it, and a rerun resumes only when its own matches
  (:func:`compare_fingerprints`, used by ``batch``, ``study`` and the pseudo-label cache).

A fingerprint must stay the same when code changes but results do not, or runs started before the change would be
refused. Each settings class therefore says, in its ``fingerprint_history``, which fields the first fingerprint
(version 1) had; a field added since is left out while it has the value that reproduces the behaviour from before it
existed. Adding a field to a settings class means adding it to that history (see :class:`FingerprintHistory`).

This module knows nothing of click: a :class:`Setting` is plain data.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import MISSING, dataclass, field
from typing import Any, Callable, Mapping

from .errors import InputError

__all__ = ["Setting", "setting", "override", "has_setting", "setting_of", "default_of", "check_range", "FingerprintHistory",
           "fingerprint", "help_text", "settings_differences", "compare_fingerprints", "TextForm", "range_form"]

_KEY = "poserefine.setting"


class _NoToken:
    """``Setting.none_as`` of a setting that a user cannot set to None."""

    def __repr__(self) -> str:
        return "NO_TOKEN"


NO_TOKEN = _NoToken()


@dataclass(frozen=True)
class TextForm:
    """How a user writes a setting whose value is not one number or name, such as a ``(lo, hi)`` range as ``lo,hi``.

    Attributes:
        parse: the text to the field's value; raises ValueError (or :class:`InputError`) saying what is wrong.
        format: the field's value as a user writes it (``parse(format(v)) == v``): how the default is shown.
        metavar: what the text looks like, for the option's usage line (``LO,HI``).
    """

    parse: Callable[[str], Any]
    format: Callable[[Any], str]
    metavar: str


@dataclass(frozen=True)
class Setting:
    """What a user may give for one field of a settings dataclass, and how it is explained.

    Attributes:
        help: the option's help text; ``{name}`` is replaced by the default of the class's field ``name`` as a user
            would give it (``{crop_size}`` -> ``256``), and ``--flag`` names another option (``cli/options.py``
            prefixes it where the options are prefixed).
        option: the option's name when it is not the field's (dashes for underscores).
        choices: the names a user may give (a choice option).
        values: when the field's values are not the names: name -> value (``{"constant": None}``).
        min, max, min_open: the range of a number (None: unbounded); ``__post_init__`` may check more (a bound that
            depends on another field), and checks a range only where it calls :func:`check_range`.
        none_as: what a user gives for None (``0`` for a size, ``"none"``); an option then accepts it beside the range.
        unit: what the number counts, where the option shows it (``"diameters"``).
        form: how a user writes a value that is not one number or name (a range ``lo,hi``, a preset with overrides).
    """

    help: str
    option: str | None = None
    choices: tuple[str, ...] | None = None
    values: Mapping[str, Any] | None = None
    min: float | None = None
    max: float | None = None
    min_open: bool = False
    none_as: Any = NO_TOKEN
    unit: str | None = None
    form: TextForm | None = None

    @property
    def names(self) -> tuple[str, ...] | None:
        """The names a user may choose from (None: not a choice)."""
        return tuple(self.values) if self.values is not None else self.choices

    def token(self, value):
        """``value`` as a user gives it (None -> ``none_as``, a value of ``values`` -> its name)."""
        if value is None and self.none_as is not NO_TOKEN:
            return self.none_as
        if self.values is not None:
            for name, v in self.values.items():
                if v == value:
                    return name
        return value

    def value(self, token):
        """What a user gave, as the field's value (the inverse of :meth:`token`)."""
        if self.none_as is not NO_TOKEN and token == self.none_as:
            return None
        if self.values is not None:
            return self.values[token]
        return token


def setting(default=MISSING, *, factory: Callable[[], Any] | Any = MISSING, help: str, kw_only: bool | Any = MISSING,
            **spec) -> Any:
    """A dataclass field with its :class:`Setting` (``help`` and ``spec``'s keywords) in its metadata."""
    return field(default=default, default_factory=factory, kw_only=kw_only,
                 metadata={_KEY: Setting(help=help, **spec)})


def override(cls: type, name: str, default=MISSING, *, factory: Callable[[], Any] | Any = MISSING) -> Any:
    """The field ``name`` of the settings dataclass ``cls`` with another default, for a subclass that redeclares it
    (the same :class:`Setting`; keyword-only where it was)."""
    f = cls.__dataclass_fields__[name]
    return field(default=default, default_factory=factory, kw_only=f.kw_only, metadata=f.metadata)


def _field(cls_or_obj, name: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(cls_or_obj) if f.name == name)


def has_setting(cls_or_obj, name: str) -> bool:
    """Whether ``name`` is a field declared with :func:`setting`."""
    f = getattr(cls_or_obj, "__dataclass_fields__", {}).get(name)
    return f is not None and _KEY in f.metadata


def setting_of(cls_or_obj, name: str) -> Setting:
    """The :class:`Setting` of the field ``name`` (KeyError: a field declared without :func:`setting`)."""
    return _field(cls_or_obj, name).metadata[_KEY]


def _default(f: dataclasses.Field):
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def default_of(cls_or_obj, name: str):
    """The default of the field ``name`` (``MISSING`` when it has none)."""
    return _default(_field(cls_or_obj, name))


def help_text(cls: type, name: str) -> str:
    """The help of the field ``name`` with its ``{field}`` placeholders filled in from ``cls``'s defaults."""
    defaults = {}
    for f in dataclasses.fields(cls):
        value = _default(f)
        defaults[f.name] = f.metadata[_KEY].token(value) if _KEY in f.metadata else value
    return setting_of(cls, name).help.format(**defaults)


def check_range(obj, *names: str) -> None:
    """Raise :class:`InputError` (naming the field) when one of the fields ``names`` of ``obj`` is outside its
    :class:`Setting`'s range (None passes where the setting has a ``none_as``)."""
    for name in names:
        spec, value = setting_of(obj, name), getattr(obj, name)
        if value is None and spec.none_as is not NO_TOKEN:
            continue
        low = spec.min is None or (value > spec.min if spec.min_open else value >= spec.min)
        if low and (spec.max is None or value <= spec.max):
            continue
        if spec.min is not None and spec.max is not None:
            raise InputError(name, f"must be {spec.min}..{spec.max}, got {value}")
        if spec.max is None:
            raise InputError(name, f"must be {'above' if spec.min_open else 'at least'} {spec.min}, got {value}")
        raise InputError(name, f"must be at most {spec.max}, got {value}")


def range_form(number: Callable[[str], Any] = float, metavar: str = "LO,HI") -> TextForm:
    """``lo,hi`` (or one number, for lo = hi) as a ``(lo, hi)`` tuple of ``number`` with lo <= hi; shown as one number
    when lo = hi."""

    def parse(text: str) -> tuple:
        try:
            values = [number(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"expected lo,hi numbers, got {text!r}") from None
        values = values * 2 if len(values) == 1 else values
        if len(values) != 2 or values[0] > values[1]:
            raise ValueError(f"expected lo,hi with lo <= hi, got {text!r}")
        return tuple(values)

    def format(value: tuple) -> str:
        lo, hi = value
        return f"{lo:g}" if lo == hi else f"{lo:g},{hi:g}"

    return TextForm(parse, format, metavar)


# ---------------------------------------------------------------------------------------------------------------
# Fingerprints
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FingerprintHistory:
    """How a settings dataclass appears in fingerprints, so that one written by an earlier version still matches.

    A class without one fingerprints every field, always (all of them were there at version 1); one that gains a
    field needs a history listing the others as ``v1_fields``.

    Attributes:
        v1_fields: the fields the first fingerprint (version 1) had: always fingerprinted.
        before: fields added since whose default is not the earlier behaviour: the value that is. Any other field
            added since is left out while it has its default. Otherwise a field added since is fingerprinted like any.
        in_effect: fields whose value has no effect in some settings: a function of the settings giving the value in
            effect, which is what is fingerprinted (and compared with ``before``).
        ignored: fields that do not change results: never fingerprinted, so a rerun may change them and still resume.
    """

    v1_fields: tuple[str, ...]
    before: Mapping[str, Any] = field(default_factory=dict)
    in_effect: Mapping[str, Callable[[Any], Any]] = field(default_factory=dict)
    ignored: tuple[str, ...] = ()

    def fields(self, settings) -> dict:
        """The fingerprinted fields of ``settings`` (an instance of the class this is the history of), nested
        settings dataclasses as dicts by their own histories."""
        doc = {}
        for f in dataclasses.fields(settings):
            if f.name in self.ignored:
                continue
            in_effect = self.in_effect.get(f.name)
            value = in_effect(settings) if in_effect else getattr(settings, f.name)
            if f.name not in self.v1_fields and value == self.before.get(f.name, _default(f)):
                continue
            doc[f.name] = _fields(value) if dataclasses.is_dataclass(value) else value
        return doc


def _fields(settings) -> dict:
    history: FingerprintHistory | None = getattr(type(settings), "fingerprint_history", None)
    if history is None:
        history = FingerprintHistory(tuple(f.name for f in dataclasses.fields(settings)))
    return history.fields(settings)


def fingerprint(settings) -> dict:
    """The settings of ``settings`` (a settings dataclass) that change results, as nested dicts of fields (each class
    by its ``fingerprint_history``), in the form they have when read back from a JSON file."""
    return json.loads(json.dumps(_fields(settings), default=str))


def _flat(doc: dict, prefix: str = "") -> dict:
    """Nested settings as ``{"a.b.c": value}`` (an empty dict stays a value)."""
    out = {}
    for k, v in doc.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v})
    return out


def settings_differences(old: dict, new: dict) -> list[str]:
    """``"<dotted name>: <old> -> <new>"`` for each setting that differs between two nested settings dicts, named down
    to the setting (None where one of them lacks it)."""
    a, b = _flat(old), _flat(new)
    return [f"{k}: {a.get(k)} -> {b.get(k)}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def compare_fingerprints(recorded: dict, current: dict, source, holds: str, remedy: str,
                         max_shown: int | None = None) -> None:
    """Refuse to go on with a folder whose recorded fingerprint is not the current one.

    Raises:
        InputError: naming ``source``: ``<holds> with other settings (<differences> differ); <remedy>``, the
            differences listed by :func:`settings_differences` (at most ``max_shown``, then how many more).
    """
    if recorded == current:
        return
    diff = settings_differences(recorded, current)
    shown = ", ".join(diff[:max_shown])
    if max_shown is not None and len(diff) > max_shown:
        shown += f" and {len(diff) - max_shown} more"
    raise InputError(source, f"{holds} with other settings ({shown} differ); {remedy}")

