"""Command-line flags built from config dataclasses: one definition per knob (CleanRL style).

Every field of a config dataclass becomes a flag ``--field-name`` whose type, default and help text are the
field's annotation, default and docstring (the string literal under the field). Nested dataclass fields
become flags of their own, named ``--<prefix>-<field>`` (or renamed by the caller). Values are checked as
they are parsed, each error naming the flag: numbers must be finite, lists non-empty and free of
duplicates. Range checks belong to the configs' own ``validate`` methods, so library users get them too.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import textwrap
import types
import typing
from typing import Any, Callable

NONE_TEXT = ("none", "null")


def field_docs(cls: type) -> dict[str, str]:
    """Map each field of dataclass ``cls`` to the docstring written under it (``""`` when there is none)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:] + [None]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _finite(kind: type) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}")
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        return value
    parse.__name__ = kind.__name__
    return parse


def _optional(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse_or_none(text: str) -> Any:
        return None if text.strip().lower() in NONE_TEXT else parse(text)
    parse_or_none.__name__ = parse.__name__
    return parse_or_none


def _sequence(item: Callable[[str], Any], length: int | None) -> Callable[[str], tuple]:
    def parse(text: str) -> tuple:
        parts = [p.strip() for p in text.split(",")]
        if not text.strip() or any(not p for p in parts):
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list (e.g. a,b,c) without empty items")
        values = tuple(item(p) for p in parts)
        if length is not None and len(values) != length:
            raise argparse.ArgumentTypeError(f"{text!r} needs exactly {length} comma-separated values")
        if length is None and len(set(values)) != len(values):
            dup = sorted({str(v) for v in values if values.count(v) > 1})
            raise argparse.ArgumentTypeError(f"{text!r} lists {', '.join(dup)} more than once")
        return values
    parse.__name__ = "list"
    return parse


def _parser_for(hint: Any) -> tuple[Callable[[str], Any] | None, bool]:
    """(string -> value parser, is_bool) for a field's type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"unsupported union type {hint!r}")
        parse, is_bool = _parser_for(rest[0])
        return (_optional(parse) if parse else None), is_bool
    if hint is bool:
        return None, True
    if hint in (int, float):
        return _finite(hint), False
    if hint is str:
        return str, False
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _sequence(_parser_for(args[0])[0], None), False
        if len(set(args)) == 1:
            return _sequence(_parser_for(args[0])[0], len(args)), False
    raise TypeError(f"unsupported config field type {hint!r}")


def _show(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def add_config_args(parser: argparse.ArgumentParser, cls: type, prefix: str = "",
                    rename: dict[str, str] | None = None, skip: tuple[str, ...] = (),
                    defaults: dict[str, Any] | None = None) -> None:
    """Add a flag per field of dataclass ``cls`` (recursing into nested dataclass fields).

    ``rename`` maps a field path (``"steps"``, ``"policy.push_prob"``) to a flag name without dashes;
    ``skip`` lists field paths to leave out; ``defaults`` replaces a field's default on this parser only.
    Fields without a default become required flags.
    """
    rename, defaults, hints, docs = rename or {}, defaults or {}, typing.get_type_hints(cls), field_docs(cls)
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        if path in skip or not f.init:
            continue
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            add_config_args(parser, hint, path + ".", rename, skip, defaults)
            continue
        flag = "--" + rename.get(path, path.replace(".", "-")).replace("_", "-")
        has_default = path in defaults or f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = defaults.get(path, f.default if f.default is not dataclasses.MISSING else
                               (f.default_factory() if f.default_factory is not dataclasses.MISSING else None))
        help_text = (docs.get(f.name, "") + (f" (default: {_show(default)})" if has_default else "")).replace("%", "%%")
        parse, is_bool = _parser_for(hint)
        dest = path.replace(".", "__")
        if is_bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=default,
                                help=help_text)
        else:
            parser.add_argument(flag, dest=dest, type=parse, default=default, required=not has_default,
                                help=help_text, metavar=f.name.upper())


def config_from_args(cls: type, args: argparse.Namespace, prefix: str = "", skip: tuple[str, ...] = (),
                     **fixed: Any) -> Any:
    """Build dataclass ``cls`` from the flags ``add_config_args`` added (``fixed`` values win; skipped fields
    keep their defaults)."""
    hints, values = typing.get_type_hints(cls), {}
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        if f.name in fixed or path in skip or not f.init:
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = config_from_args(hints[f.name], args, path + ".", skip)
        else:
            values[f.name] = getattr(args, path.replace(".", "__"))
    return cls(**values, **fixed)
