"""The weights of L_self's terms (:class:`LossWeights`, a dataclass of one field per registered term) and the terms'
names; torch-free, so that the settings and the CLI that read them load at once."""

from __future__ import annotations

from dataclasses import field, fields, make_dataclass

from ..settings import FingerprintHistory
from .terms import TERMS, LossTerm

__all__ = ["LOSS_TERMS", "LossWeights", "weights_class"]

LOSS_TERMS: tuple[str, ...] = tuple(t.name for t in TERMS)
"""The terms' names in the paper's order (:data:`.terms.TERMS`)."""


def _without(self, *terms: str):
    """A copy with the named terms switched off."""
    names = tuple(t.name for t in self.terms)
    unknown = set(terms) - set(names)
    if unknown:
        raise ValueError(f"unknown loss terms {sorted(unknown)}; terms are {names}")
    return type(self)(**{f.name: 0.0 if f.name in terms else getattr(self, f.name) for f in fields(self)})


def _only(self, *terms: str):
    """A copy with every term but the named ones switched off."""
    return self.without(*[t.name for t in self.terms if t.name not in terms])


def weights_class(terms: tuple[LossTerm, ...], name: str = "LossWeights", module: str = __name__) -> type:
    """A dataclass of one float field per term of ``terms`` (its default the term's weight), with ``without`` /
    ``only`` and ``terms`` (the registry a :class:`SelfLoss` of such weights computes): :class:`LossWeights` is the
    one of :data:`.terms.TERMS`; a class of other terms (a test's) needs no change anywhere else."""
    # a term added since version 1 is left out of fingerprints while it is off, as runs from before it were
    history = FingerprintHistory(v1_fields=tuple(t.name for t in terms if t.in_v1),
                                 before={t.name: 0.0 for t in terms if not t.in_v1})
    cls = make_dataclass(name, [(t.name, float, field(default=t.weight)) for t in terms],
                         namespace={"terms": tuple(terms), "without": _without, "only": _only,
                                    "fingerprint_history": history})
    cls.__module__ = module
    cls.__doc__ = ("Balance factors of L_self's terms, 0 switches a term off; the defaults are "
                   + ", ".join(f"{t.name} = {t.weight:g}" for t in terms) + " (fields: the terms' names, in order).")
    return cls


LossWeights = weights_class(TERMS)
"""The weights of :data:`.terms.TERMS` (Self6D's alpha = 0.2 for ab, beta = 1.0 for ms_ssim, gamma = 0.15 for
perceptual, eta = 100 for geom; mask 1): ``LossWeights(perceptual=0.0)``, ``.without("geom")``, ``.only("mask")``."""
