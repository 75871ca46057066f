"""What an option class's constructor says about its config: each parameter's type and range, read from its annotation.

A model, loss or data source types its own keys where they are used: ``width: Annotated[int, Range(min=1)]``,
``stage: Literal["joint", "coarse", "fine"]``, ``dilations: Annotated[Sequence[int], Range(min=1)]`` (for a list the
bounds hold for each value; ``length`` fixes how many). ``depthbench.config.rules`` checks ``model.net``, ``loss.fn``
and ``data.source`` against the class their ``_target_`` names with ``spec``; nothing else repeats the signature.
"""
from __future__ import annotations

import collections.abc
import inspect
import types
import typing
from dataclasses import dataclass, field

__all__ = ["Range", "Spec", "spec"]


@dataclass(frozen=True)
class Range:
    """Inclusive (``min``, ``max``) and exclusive (``gt``, ``lt``) bounds, and for a list its ``length``."""
    min: float | None = None
    gt: float | None = None
    max: float | None = None
    lt: float | None = None
    length: int | None = None

    def rule(self) -> dict:
        return {k: v for k, v in vars(self).items() if v is not None}


@dataclass(frozen=True)
class Spec:
    """One constructor parameter as a config key: ``kind`` is int, float, bool or str (None: any value), ``items``
    says a list of them, ``rule`` holds the range keys (min/gt/max/lt, length, choices) ``rules`` checks."""
    kind: type | None
    items: bool = False
    optional: bool = False
    rule: dict = field(default_factory=dict)
    default: typing.Any = inspect.Parameter.empty
    required: bool = False

    def describe(self) -> str:
        """What it takes, as a clause: "an integer", "one of joint, coarse, fine", "a list of 2 integers or null"."""
        one = {int: "an integer", float: "a number", bool: "true or false", str: "a string",
               None: "any value"}[self.kind]
        if "choices" in self.rule:
            one = "one of " + ", ".join(map(str, self.rule["choices"]))
        if self.items:
            many = {int: "integers", float: "numbers", bool: "true/false values", str: "strings", None: "values"}
            one = " ".join(["a list of", *([str(self.rule["length"])] if "length" in self.rule else []),
                            many[self.kind]])
        return f"{one} or null" if self.optional else one

    def wrong_type(self, value) -> bool:
        """Whether ``value`` (plain Python: a list, not a ListConfig) is not of this parameter's type."""
        if value is None:
            return not self.optional
        if self.items:
            return not isinstance(value, (list, tuple)) or any(_not_kind(v, self.kind) for v in value)
        return _not_kind(value, self.kind)


def _not_kind(value, kind) -> bool:
    if kind is None:
        return False
    if kind is bool:
        return not isinstance(value, bool)
    if isinstance(value, bool):  # true is not a number here
        return True
    return not isinstance(value, (int, float) if kind is float else kind)


def spec(cls) -> dict[str, Spec]:
    """Every keyword parameter of ``cls``'s constructor (or of a function) as a ``Spec``, in signature order."""
    fn = cls.__init__ if inspect.isclass(cls) else cls
    hints = typing.get_type_hints(fn, include_extras=True)
    out = {}
    for name, p in inspect.signature(fn).parameters.items():
        if name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        s = _from_hint(hints.get(name, typing.Any))
        out[name] = Spec(s.kind, s.items, s.optional or p.default is None, s.rule, p.default, p.default is p.empty)
    return out


def _from_hint(hint) -> Spec:
    rule: dict = {}
    if typing.get_origin(hint) is typing.Annotated:
        hint, *extras = typing.get_args(hint)
        for extra in extras:
            if isinstance(extra, Range):
                rule.update(extra.rule())
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):  # X | None: optional; a union of two kinds is not checked here
        rest = [a for a in args if a is not type(None)]
        inner = _from_hint(rest[0]) if len(rest) == 1 else Spec(None)
        return Spec(inner.kind, inner.items, len(rest) < len(args) or inner.optional, {**inner.rule, **rule})
    if origin is typing.Literal:
        return Spec(type(args[0]), rule={"choices": tuple(args), **rule})
    if origin in (list, tuple, collections.abc.Sequence):
        if origin is tuple and args and args[-1] is not Ellipsis:
            rule.setdefault("length", len(args))
        item = _from_hint(args[0]) if args else Spec(None)
        return Spec(item.kind, True, rule={**item.rule, **rule})
    if hint in (int, float, bool, str):
        return Spec(hint, rule=rule)
    return Spec(None, rule=rule)  # a type a config cannot spell (a module, a tensor): not checked here
