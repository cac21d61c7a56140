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
import functools
import inspect
import math
import re
import textwrap
import types
import typing
from typing import Any, Callable

NONE_TEXT = ("none", "null")


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (``error: argument --x: ...``), exit code 2
    (its subparsers are of the same class)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"error: {message}\n")


def field_docs(cls: type) -> dict[str, str]:
    """Map each field of dataclass ``cls`` to the docstring written under it (``""`` when there is none)."""
    return dict(_field_docs(cls))


@functools.lru_cache(maxsize=None)
def _field_docs(cls: type) -> dict[str, str]:  # parsing the source takes ~10 ms a class: once per process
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


def value_parser(hint: Any) -> Callable[[str], Any]:
    """The string -> value parser ``add_config_args`` uses for a field of type ``hint`` (finite numbers,
    ``none`` for optionals, comma-separated non-empty duplicate-free lists); for hand-written flags."""
    parse, is_bool = _parser_for(hint)
    if is_bool:
        raise TypeError("booleans are flags (--x / --no-x), not values")
    return parse


def _show(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def add_config_args(parser: argparse.ArgumentParser, cls: type, prefix: str = "",
                    rename: dict[str, str] | None = None, skip: tuple[str, ...] = (),
                    defaults: dict[str, Any] | None = None, choices: dict[str, Any] | None = None,
                    flag_prefix: str | None = None) -> dict[str, str]:
    """Add a flag per field of dataclass ``cls`` (recursing into nested dataclass fields); returns
    {field path: flag} for the flags added (to name the flag in a config's validation error).

    A field's path is ``prefix`` + its name (``"policy.push_prob"``); its flag is ``--`` + the path with
    dashes (``--policy-push-prob``). ``rename`` maps a field path to a flag name without dashes, or the
    path of a nested config to the flag prefix of its fields (``{"mpc": ""}`` makes ``mpc.alpha``
    ``--alpha``, ``{"mpc.cem": "cem"}`` makes ``mpc.cem.samples`` ``--cem-samples``). ``skip`` lists field
    paths to leave out; ``defaults`` replaces a field's default on this parser only; ``choices`` maps a field
    path to its valid values, listed in the help (the config's ``validate`` still checks them, so the
    library and the CLI give the same message). Fields without a default become required flags.
    """
    rename, defaults, choices = rename or {}, defaults or {}, choices or {}
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    if flag_prefix is None:
        flag_prefix = prefix.rstrip(".").replace(".", "-")
    flags: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        if path in skip or not f.init:
            continue
        hint = hints[f.name]
        own = rename.get(path, f"{flag_prefix}-{f.name}" if flag_prefix else f.name)
        if dataclasses.is_dataclass(hint):
            flags.update(add_config_args(parser, hint, path + ".", rename, skip, defaults, choices, own))
            continue
        flag = "--" + own.replace("_", "-")
        has_default = path in defaults or f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = defaults.get(path, f.default if f.default is not dataclasses.MISSING else
                               (f.default_factory() if f.default_factory is not dataclasses.MISSING else None))
        valid = f" (one of: {', '.join(map(str, choices[path]))})" if path in choices else ""
        help_text = (docs.get(f.name, "") + valid + (f" (default: {_show(default)})" if has_default else "")
                     ).replace("%", "%%")
        parse, is_bool = _parser_for(hint)
        dest = path.replace(".", "__")
        if is_bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=default,
                                help=help_text)
        else:
            parser.add_argument(flag, dest=dest, type=parse, default=default, required=not has_default,
                                help=help_text, metavar=f.name.upper())
        flags[path] = flag
    return flags


def flag_message(message: str, flags: dict[str, str]) -> str:
    """A config's validation message for the CLI: ``argument --flag: ...`` for the field path (a key of
    ``flags``) the message names first as a whole word (``"mpc.alpha must be ..."`` -> ``--alpha``), without
    a leading ``path:``; the message unchanged when it names no field."""
    best = None
    for path, flag in flags.items():
        m = re.search(rf"(?<![\w.-]){re.escape(path)}(?![\w-])", message)
        if m and (best is None or m.start() < best[0]):
            best = (m.start(), path, flag)
    if best is None:
        return message
    _, path, flag = best
    return f"argument {flag}: " + (message[len(path) + 2:] if message.startswith(path + ": ") else message)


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
