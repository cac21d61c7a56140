"""Flags built from config dataclasses: names, types, defaults and docstrings come from the dataclass."""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import pytest

from adajepa_mini.config_cli import add_config_args, config_from_args, field_docs


@dataclass
class Inner:
    """A nested config."""

    speed: tuple[float, float] = (0.1, 0.2)
    """range of speeds"""
    rate: float = 0.5
    """a rate in %"""


@dataclass
class Outer:
    """A config with every supported field type."""

    out: str
    """where to write"""
    steps: int = 3
    """how many steps"""
    minutes: float | None = None
    """budget (None: no budget)"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds to run"""
    fast: bool = False
    """go fast"""
    inner: Inner = field(default_factory=Inner)
    """nested"""


class RaisingParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise ValueError(message)


def parser(**kw) -> argparse.ArgumentParser:
    p = RaisingParser(prog="t")
    add_config_args(p, Outer, **kw)
    return p


def test_docstrings_defaults_and_nested_fields_make_the_flags():
    assert field_docs(Outer)["minutes"] == "budget (None: no budget)" and field_docs(Inner)["rate"] == "a rate in %"
    help_text = " ".join(parser().format_help().split())
    assert "--steps STEPS how many steps (default: 3)" in help_text
    assert "--seeds SEEDS seeds to run (default: 0,1,2)" in help_text and "--inner-rate" in help_text
    cfg = config_from_args(Outer, parser().parse_args(["--out", "x"]))
    assert cfg == Outer(out="x")
    cfg = config_from_args(Outer, parser().parse_args(
        ["--out", "x", "--steps", "7", "--minutes", "2.5", "--seeds", "4,5", "--fast", "--inner-speed", "1,2",
         "--inner-rate", "0.25"]))
    assert cfg == Outer(out="x", steps=7, minutes=2.5, seeds=(4, 5), fast=True, inner=Inner((1.0, 2.0), 0.25))
    assert config_from_args(Outer, parser().parse_args(["--out", "x", "--minutes", "none"])).minutes is None


def test_rename_skip_defaults_and_fixed_values():
    p = parser(rename={"steps": "adapt-steps", "inner.rate": "push-rate"}, skip=("fast",), defaults={"steps": 9})
    args = p.parse_args(["--out", "x", "--push-rate", "0.75"])
    assert args.steps == 9 and not hasattr(args, "fast")
    cfg = config_from_args(Outer, args, skip=("fast",), out="fixed")
    assert cfg.out == "fixed" and cfg.steps == 9 and cfg.inner.rate == 0.75 and cfg.fast is False
    with pytest.raises(ValueError):
        p.parse_args(["--out", "x", "--steps", "2"])  # renamed: the old flag is gone


@pytest.mark.parametrize("flag,value,message", [
    ("--steps", "2.5", "is not an integer"), ("--steps", "abc", "is not an integer"),
    ("--minutes", "nan", "is not a finite number"), ("--inner-rate", "inf", "is not a finite number"),
    ("--inner-rate", "-1e999", "is not a finite number"), ("--seeds", "", "comma-separated list"),
    ("--seeds", "1,,2", "comma-separated list"), ("--seeds", "1,x", "is not an integer"),
    ("--seeds", "1,2,1", "lists 1 more than once"), ("--inner-speed", "1,2,3", "exactly 2"),
])
def test_bad_values_name_the_flag(flag, value, message):
    with pytest.raises(ValueError) as e:  # argparse's message: "argument FLAG: ..."
        parser().parse_args(["--out", "x", f"{flag}={value}"])
    assert flag in str(e.value) and message in str(e.value)


def test_a_required_field_without_default_is_required():
    with pytest.raises(ValueError, match="--out"):
        parser().parse_args([])
