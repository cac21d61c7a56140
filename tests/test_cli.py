"""The command line (issues 15 and 16): flags come from the config dataclasses, hostile input is refused
before any work with one ``error:`` line naming the flag, outputs are checked first and only the project's
own outputs are replaced, and the commands in the README and the results still parse and validate."""
from __future__ import annotations

import dataclasses
import json
import math
import re
import shlex
from pathlib import Path

import pytest
import torch

from adajepa_mini import cli
from adajepa_mini.adaptation import AdaptConfig
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.config_cli import config_from_args, field_docs
from adajepa_mini.data import CollectConfig, PolicyConfig
from adajepa_mini.decoder import DecoderConfig, is_decoder_file
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import CEMConfig, GDConfig
from adajepa_mini.recipes import RECIPES, RecipeRun
from adajepa_mini.result_files import read_result
from adajepa_mini.train import TrainConfig, is_run_dir
from test_tables import TABLE_DIRS  # the result folders (tests/ is on sys.path: no __init__.py)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "adajepa_mini" / "checkpoints" / "pusht.pt"
NAN, INF = float("nan"), float("inf")


def snapshot(root: Path) -> list[tuple[str, bytes]]:
    """Every path under ``root`` with the bytes of the files (to show nothing changed)."""
    return sorted((str(p), p.read_bytes() if p.is_file() else b"") for p in root.rglob("*"))


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if any command gets past its checks into real work."""
    import adajepa_mini.compare as C
    import adajepa_mini.data as D
    import adajepa_mini.decoder as DEC
    import adajepa_mini.evaluation as E
    import adajepa_mini.recipes as R
    import adajepa_mini.train as T

    def refuse(*a, **k):
        raise AssertionError("work started before the input was refused")
    for module, name in ((E, "load_checkpoint"), (E, "make_problems"), (C, "load_checkpoint"), (T, "_train"),
                         (DEC, "load_checkpoint"), (D, "rollout"), (R, "collect"), (R, "train")):
        monkeypatch.setattr(module, name, refuse)


# --------------------------------------------------------------------------- hostile values
BASES = {
    "collect": lambda out: ["collect", "--out", str(out / "ds"), "--quiet"],
    "train": lambda out: ["train", "--data", str(out / "data"), "--out", str(out / "run"), "--quiet"],
    "train-decoder": lambda out: ["train-decoder", "--checkpoint", str(SHIPPED), "--out", str(out / "dec.pt"), "--quiet"],
    "evaluate": lambda out: ["evaluate", "--checkpoint", str(SHIPPED), "--out", str(out / "ev.json"), "--quiet"],
    "compare": lambda out: ["compare", "--checkpoint", str(SHIPPED), "--out", str(out / "cmp.json"), "--quiet"],
    "recipe": lambda out: ["recipe", "quick", "--root", str(out), "--quiet"],
}
NUMBERS = ["nan", "inf", "-inf", "-1", "0", "1e12", "1" + "0" * 30]
"""the bad numbers every numeric knob is tried with (each refused unless the knob allows it, see ALLOWED)"""
NUMERIC = {
    "collect": ["--trajectories", "--steps", "--image-size", "--seed", "--test-fraction", "--push-prob",
                "--policy-wander-std", "--policy-noise"],
    "train": ["--minutes", "--epochs", "--steps", "--batch-size", "--lr-encoder", "--lr-predictor",
              "--lr-action-proprio", "--warmup-steps", "--min-lr-ratio", "--weight-decay", "--curvature-weight",
              "--variance-weight", "--covariance-weight", "--reconstruction-weight", "--shape-weight", "--seed",
              "--val-windows", "--log-every"],
    "train-decoder": ["--epochs", "--minutes", "--batch-size", "--lr", "--seed"],
    "evaluate": ["--episodes", "--batch", "--goal-offset", "--goal-min-block-move", "--goal-min-block-turn",
                 "--max-steps", "--alpha", "--cem-horizon", "--cem-samples", "--cem-topk", "--cem-iterations",
                 "--cem-init-std", "--cem-min-std", "--cem-action-clamp"],
    "evaluate --planner gd": ["--gd-horizon", "--gd-steps", "--gd-lr", "--gd-action-clamp"],
    "evaluate --adapt predlast+enclast": ["--adapt-steps", "--pred-lr", "--enc-lr", "--lr-scale", "--lr-decay",
                                          "--adapt-every", "--gate", "--adapt-chunk-rows"],
    "evaluate --adapt lora": ["--adapt-lora-rank", "--adapt-lora-alpha"],
    "compare": ["--episodes", "--max-steps", "--alpha", "--adapt-steps", "--lr-scale", "--gate"],
    "recipe": ["--seed"],
}
ALLOWED = {("--seed", "0"), ("--alpha", "0"), ("--cem-min-std", "0"), ("--warmup-steps", "0"), ("--min-lr-ratio", "0"),
           ("--weight-decay", "0"), ("--curvature-weight", "0"), ("--variance-weight", "0"),
           ("--covariance-weight", "0"), ("--reconstruction-weight", "0"), ("--shape-weight", "0"),
           ("--adapt-steps", "0"), ("--gate", "0"), ("--push-prob", "0"), ("--policy-wander-std", "0"),
           ("--policy-noise", "0"), ("--test-fraction", "0"), ("--goal-min-block-move", "0"),
           ("--goal-min-block-turn", "0")}
"""(flag, value) pairs of NUMBERS that are valid (0 is a legitimate weight, seed, count of steps, ...)"""
NUMERIC_CASES = [(cmd, flag, value) for cmd, flags in NUMERIC.items() for flag in flags for value in NUMBERS
                 if (flag, value) not in ALLOWED]

OTHER_CASES = [  # (command + fixed args, the flag's args, the flag the message must name)
    # malformed, empty and duplicate lists
    ("evaluate", ["--seeds", "1,,2"], "--seeds"), ("evaluate", ["--seeds", "1,1"], "--seeds"),
    ("evaluate", ["--seeds", ""], "--seeds"), ("evaluate", ["--seeds", "0,x"], "--seeds"),
    ("evaluate", ["--seeds", "-3"], "--seeds"), ("collect", ["--shapes", ""], "--shapes"),
    ("collect", ["--shapes", "T,,L"], "--shapes"), ("collect", ["--shapes", "T,T"], "--shapes"),
    ("collect", ["--policy-segment", "5"], "--policy-segment"), ("collect", ["--policy-segment", "9,3"], "--policy-segment"),
    ("collect", ["--policy-push-speed", "0.3,nan"], "--policy-push-speed"),
    ("compare", ["--presets", ""], "--presets"), ("compare", ["--presets", "lora,lora"], "--presets"),
    ("compare", ["--presets", "frozen"], "--presets"), ("compare", ["--presets", "predeverything"], "--presets"),
    ("compare", ["--grid", "lora_rank=4"], "--grid"), ("compare", ["--grid", "lr_scale="], "--grid"),
    ("compare", ["--grid", "lr_scale=1,,3"], "--grid"), ("compare", ["--grid", "lr_scale=1,1"], "--grid"),
    ("compare", ["--grid", "lr_scale=-1"], "--grid"), ("compare", ["--grid", "lr_scale=nan"], "--grid"),
    ("compare", ["--grid", "steps=1.5"], "--grid"), ("compare", ["--grid", "stop_grad=maybe"], "--grid"),
    ("compare", ["--grid", "gate=1", "--grid", "gate=2"], "--grid"),
    # bad choices (the message lists the valid ones)
    ("evaluate", ["--planner", "mppi"], "--planner"), ("evaluate", ["--cost-mode", "best"], "--cost-mode"),
    ("evaluate", ["--shape", "star"], "--shape"), ("evaluate", ["--shift", "fog"], "--shift"),
    ("evaluate", ["--env", "maze9"], "--env"), ("evaluate", ["--adapt", "everything"], "--adapt"),
    ("evaluate --adapt lora", ["--optimizer", "lbfgs"], "--optimizer"),
    ("evaluate --adapt lora", ["--gate-on", "max"], "--gate-on"),
    ("evaluate --adapt lora", ["--buffer", "fifo"], "--buffer"), ("evaluate --adapt lora", ["--buffer", "recent0"], "--buffer"),
    ("evaluate --adapt lora", ["--buffer", "hard100000"], "--buffer"),
    ("evaluate --adapt custom", ["--adapt-custom", "a,a"], "--adapt-custom"),
    ("train", ["--preset", "huge"], "--preset"), ("train", ["--lr-schedule", "step"], "--lr-schedule"),
    ("train", ["--shape-order", "5"], "--shape-order"), ("train", ["--device", "tpu"], "--device"),
    ("collect", ["--env", "atari"], "--env"), ("collect", ["--shapes", "T,hexagon"], "--shapes"),
    ("recipe", ["--ship"], "--ship"), ("recipe", ["--device", "tpu"], "--device"),
    ("train-decoder", ["--device", "tpu"], "--device"),
    # a knob given without the thing it modifies
    ("evaluate", ["--adapt-steps", "3"], "--adapt-steps"), ("evaluate", ["--pred-lr", "0.01"], "--pred-lr"),
    ("evaluate", ["--no-stop-grad"], "--stop-grad"),
    ("evaluate --adapt predlast+enclast", ["--adapt-lora-rank", "4"], "--adapt-lora-rank"),
    ("evaluate --adapt predlast+enclast", ["--adapt-custom", "predictor.*"], "--adapt-custom"),
    ("evaluate --adapt lora --gate 0", ["--gate-on", "newest"], "--gate-on"),
    ("evaluate --adapt custom", [], "--adapt"),
    ("evaluate", ["--planner", "gd", "--cem-samples", "100"], "--cem-samples"),
    ("evaluate", ["--gd-steps", "5"], "--gd-steps"),
    ("evaluate --env pointmaze", ["--goal-min-block-turn", "0.5"], "--goal-min-block-turn"),
    ("evaluate --planner oracle --data x", ["--alpha", "2"], "--alpha"),
    ("evaluate --planner oracle --data x", ["--batch", "10"], "--batch"),
    ("evaluate --planner oracle --data x", ["--adapt", "lora"], "--adapt"),
    ("evaluate", ["--shift-level", "3"], "--shift-level"), ("evaluate", ["--shift", "red_block", "--shift-level", "3"],
                                                             "--shift-level"),
    ("evaluate", ["--shift", "blur", "--shift-level", "1e9"], "--shift-level"),
    ("evaluate", ["--shift-at", "3"], "--shift-at"), ("evaluate", ["--shift", "dark", "--shift-at", "20"], "--shift-at"),
    ("evaluate --env pointmaze", ["--shift-at", "2"], "--shift-at"), ("compare", ["--shift-at", "2"], "--shift-at"),
    ("evaluate", ["--batch", "1000", "--cem-samples", "1000"], "--batch"),
    ("evaluate", ["--cem-topk", "300"], "--cem-topk"),
    ("compare", ["--grid", "lr_scale=1,3", "--lr-scale", "2"], "--grid"),
    ("compare", ["--planner", "oracle"], "--planner"),
    ("compare --presets predlast+enclast", ["--adapt-lora-rank", "4"], "--adapt-lora-rank"),
    ("train", ["--epochs", "2", "--steps", "3"], "--epochs"), ("train", ["--shape-order", "4"], "--shape-order"),
    ("train", ["--lr-schedule", "constant", "--warmup-steps", "10"], "--warmup-steps"),
    ("evaluate --checkpoint none", ["--planner", "gd"], "--checkpoint"),
    # outputs that cannot be written (checked before any work)
    ("evaluate", ["--out", "/proc/adajepa.json"], "--out"), ("evaluate", ["--out", "x.txt"], "--out"),
    ("evaluate", ["--out", str(SHIPPED) + "/x.json"], "--out"), ("train", ["--out", "/proc/run"], "--out"),
    ("train-decoder", ["--out", "/proc/dec.pt"], "--out"), ("collect", ["--out", "/proc/ds"], "--out"),
    # unknown flags and commands, global options
    ("evaluate", ["--bogus", "1"], "--bogus"), ("train", ["--minutes"], "--minutes"),
]


def _argv(command: str, out: Path, extra: list[str]) -> list[str]:
    name, *fixed = command.split()
    return BASES[name](out) + fixed + extra


def _refused(argv: list[str], capsys, tmp_path: Path, flag: str, value: str | None = None) -> str:
    (tmp_path / "keep.txt").write_text("precious")
    before = snapshot(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err          # one line, no traceback
    assert flag in err, err
    if value:  # the message shows the value (as given, or as the number it was read as)
        shown = {value.lower()} | ({str(float(value))} if re.fullmatch(r"-?[0-9.e]+", value) else set())
        assert any(v in err.lower() for v in shown), err
    assert snapshot(tmp_path) == before                                        # nothing written, nothing changed
    return err


@pytest.mark.parametrize("command,flag,value", NUMERIC_CASES, ids=[f"{c}|{f}={v}" for c, f, v in NUMERIC_CASES])
def test_bad_numbers_are_refused_before_work(command, flag, value, tmp_path, capsys, no_work):
    _refused(_argv(command, tmp_path / "out", [f"{flag}={value}"]), capsys, tmp_path, flag, value)


@pytest.mark.parametrize("command,extra,flag", OTHER_CASES, ids=[f"{c}|{' '.join(e)}" for c, e, _ in OTHER_CASES])
def test_bad_lists_choices_combinations_and_outputs_are_refused_before_work(command, extra, flag, tmp_path, capsys,
                                                                            no_work):
    err = _refused(_argv(command, tmp_path / "out", extra), capsys, tmp_path, flag)
    if "valid" in err:  # a bad choice lists the valid ones
        assert re.search(r"valid [a-z ]+: \S", err), err


def test_choice_errors_list_the_valid_values(capsys, tmp_path, no_work):
    assert cli.main(_argv("evaluate", tmp_path, ["--planner", "mppi"])) == 2
    assert "valid planners: cem, gd, oracle" in capsys.readouterr().err
    assert cli.main(["recipe", "nope"]) == 2
    err = capsys.readouterr().err
    assert all(name in err for name in RECIPES)
    assert cli.main(["--threads", "0", "recipe", "quick"]) == 2
    assert "argument --threads: threads must be an integer in [1, 1024], got 0" in capsys.readouterr().err


# ----------------------------------------------------------------- the library gives the same errors
@pytest.mark.parametrize("make,field", [
    (lambda: EvalConfig(checkpoint="x", mpc=MPCConfig(alpha=NAN)), "mpc.alpha"),
    (lambda: EvalConfig(checkpoint="x", mpc=MPCConfig(alpha=-1.0)), "mpc.alpha"),
    (lambda: EvalConfig(checkpoint="x", seeds=(1, 1)), "seeds"),
    (lambda: EvalConfig(checkpoint="x", seeds=()), "seeds"),
    (lambda: EvalConfig(checkpoint="x", episodes=10**9), "episodes"),
    (lambda: EvalConfig(checkpoint="x", goal_min_block_turn=4.0), "goal_min_block_turn"),
    (lambda: EvalConfig(checkpoint="x", goal_min_block_move=NAN), "goal_min_block_move"),
    (lambda: EvalConfig(checkpoint="x", mpc=MPCConfig(cem=CEMConfig(samples=10**6))), "mpc.cem.samples"),
    (lambda: EvalConfig(checkpoint="x", mpc=MPCConfig(planner="gd", gd=GDConfig(lr=INF))), "mpc.gd.lr"),
    (lambda: EvalConfig(checkpoint="x", mpc=MPCConfig(planner="gd", cem=CEMConfig(samples=8))), "mpc.cem.samples"),
    (lambda: TrainConfig(data="d", out="o", minutes=NAN), "minutes"),
    (lambda: TrainConfig(data="d", out="o", batch_size=10**6), "batch_size"),
    (lambda: DecoderConfig(checkpoint="c", epochs=0), "epochs"),
    (lambda: AdaptConfig(preset="frozen", steps=4), "steps"),
    (lambda: AdaptConfig(steps=10**6), "steps"),
    (lambda: RecipeRun(name="quick", ship=True), "ship"),
])
def test_library_configs_refuse_the_same_values(make, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        make().validate()


def test_every_mpc_loop_bounds_its_work():
    from adajepa_mini.mpc import run_episodes
    with pytest.raises(ValueError, match=r"mpc\.max_steps|max_steps must be an integer in \[1, 1000\]"):
        next(run_episodes(None, [], MPCConfig(max_steps=10**6)))


# -------------------------------------------------------------------------- one definition per knob
COMMAND_CONFIGS = {  # command -> (config class, path prefix, skipped paths)
    "collect": [(CollectConfig, "", ("policy",)), (PolicyConfig, "policy.", ())],
    "train": [(TrainConfig, "", ())],
    "train-decoder": [(DecoderConfig, "", ())],
    "evaluate": [(EvalConfig, "", ("mpc",)), (MPCConfig, "mpc.", ("cem", "gd")), (CEMConfig, "mpc.cem.", ()),
                 (GDConfig, "mpc.gd.", ()), (AdaptConfig, "adapt.", ("buffer_size",))],
    "compare": [(EvalConfig, "", ("mpc", "overwrite")), (MPCConfig, "mpc.", ("cem", "gd")), (AdaptConfig, "adapt.",
                                                                               ("buffer_size", "preset"))],
    "recipe": [(RecipeRun, "", ("name",))],
}


def _help(command: str, capsys, monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "200")
    assert cli.main([command, "--help"]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", sorted(COMMAND_CONFIGS))
def test_help_shows_every_field_docstring_and_default(command, capsys, monkeypatch):
    text = "".join(_help(command, capsys, monkeypatch).split())
    for cls, _, skip in COMMAND_CONFIGS[command]:
        for name, doc in field_docs(cls).items():
            if name not in skip:
                assert "".join(doc.split()) in text, f"{command}: {cls.__name__}.{name}"
    if command == "evaluate":  # defaults come from the dataclasses (evaluate runs frozen unless told)
        assert f"(default:{EvalConfig.episodes})" in text and f"(default:{MPCConfig.max_steps})" in text
        assert "(default:frozen)" in text and f"(default:{CEMConfig.samples})" in text


def test_flags_build_the_same_configs_as_the_dataclass_defaults():
    p = cli.build_parser()
    args = p.parse_args(["evaluate", "--checkpoint", "c"])
    assert config_from_args(EvalConfig, args) == EvalConfig(checkpoint="c")
    assert cli._adapt_config(args) == AdaptConfig(preset="frozen")
    args = p.parse_args(["train", "--data", "d", "--out", "o"])
    assert config_from_args(TrainConfig, args) == TrainConfig(data="d", out="o")
    args = p.parse_args(["collect", "--out", "o", "--push-prob", "0.5"])
    assert config_from_args(CollectConfig, args) == CollectConfig(out="o", policy=PolicyConfig(push_prob=0.5))
    args = p.parse_args(["train-decoder", "--checkpoint", "c"])
    assert config_from_args(DecoderConfig, args) == DecoderConfig(checkpoint="c")


def test_recipe_help_lists_every_registered_recipe(capsys, monkeypatch):
    text = "".join(_help("recipe", capsys, monkeypatch).split())
    for name, recipe in RECIPES.items():
        assert name in text and "".join(recipe.about.split()) in text
        recipe.validate(name)


def _code_commands(block: str) -> list[str]:
    """The commands of a fenced code block: one a line (backslash continuations joined, comments cut), with
    ``C="python -m adajepa_mini ..."`` / ``$C more args`` expanded."""
    found, env = [], {}
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"\s#.*", "", line).strip()
        if m := re.fullmatch(r'(\w+)="python -m adajepa_mini ([^"]*)"', line):
            env[m[1]] = m[2]
        elif (m := re.match(r"\$(\w+)\b(.*)", line)) and m[1] in env:
            found.append(env[m[1]] + m[2])
        elif m := re.search(r"python -m adajepa_mini (.*)", line):
            found.append(m[1])
    return found


def _documented_commands(records: bool = False) -> list[str]:
    """``python -m adajepa_mini ...`` commands in the README, docs/ and results/README.md (instructions), or
    with ``records`` those the result files record (each result's markdown and summary: how it was typed
    then, under the defaults of then), without placeholders (CKPT, DIR, <command>, ...)."""
    folders = TABLE_DIRS  # the folders of result tables and summaries (test_tables owns the list)
    if records:
        pages = [p for d in folders for p in sorted(d.glob("*.md")) if p.name != "README.md"]
    else:
        pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
                 *(d / "README.md" for d in folders)]
    found = []
    for text in (p.read_text() for p in pages if p.is_file()):
        for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
            found += _code_commands(block)
        prose = re.sub(r"```.*?```", "", text, flags=re.S).replace("\n", " ")
        found += re.findall(r"`python -m adajepa_mini ([^`]*)`", prose)  # inline code, possibly wrapped
    for p in (p for d in folders for p in sorted(d.glob("*.json"))) if records else ():
        command = json.loads(p.read_text()).get("command", "")
        if command.startswith("python -m adajepa_mini "):
            found.append(command[len("python -m adajepa_mini "):])
    keep = []
    for c in dict.fromkeys(c.strip() for c in found):
        words = shlex.split(c)
        if len(words) > 1 and words[0] in (*BASES, "tables") and not any(
                re.fullmatch(r"[A-Z]{2,}(/.*)?|[MN]|<.*>|\.\.\.?", w) for w in words[1:]):
            keep.append(c)
    return keep


DOCUMENTED = _documented_commands()
RECORDED = [c for c in _documented_commands(records=True) if c not in DOCUMENTED]


@pytest.mark.parametrize("command", RECORDED)
def test_recorded_commands_still_parse(command):
    """A result's recorded command still names real commands and flags (a later default may make it mean
    something else: results/README.md gives the command that repeats each recorded run today)."""
    assert cli.build_parser().parse_args(shlex.split(command)).command


def test_the_documented_commands_were_found():
    assert len(DOCUMENTED) >= 30 and {shlex.split(c)[0] for c in DOCUMENTED} >= {"collect", "train", "evaluate",
                                                                                   "compare", "recipe"}


@pytest.mark.parametrize("command", DOCUMENTED)
def test_documented_commands_still_parse_and_validate(command):
    from adajepa_mini.compare import parse_grid, variants

    args = cli.build_parser().parse_args(shlex.split(command))
    name = args.command
    if name in ("evaluate", "compare"):
        cfg = config_from_args(EvalConfig, args)
        cfg.validate()
        if name == "evaluate":
            cli._adapt_config(args).validate()
        else:
            overrides = {k: v for k, v in dataclasses.asdict(cli._adapt_config(args, preset="lora")).items()
                         if k != "preset"}
            variants(list(args.presets), overrides, parse_grid(args.grid or []))
    elif name == "train":
        cfg = config_from_args(TrainConfig, args)
        if cfg.device.startswith("cuda") and not torch.cuda.is_available():  # a GPU command, checked as on a GPU
            cfg = dataclasses.replace(cfg, device="cpu")
        cfg.validate()
    elif name == "collect":
        config_from_args(CollectConfig, args).validate()
    elif name == "recipe":
        assert args.name in RECIPES
    elif name == "tables":
        from adajepa_mini.tables import parser
        parser().parse_args(args.rest)


def test_tables_is_a_command(capsys):
    assert cli.main(["tables", "command", str(REPO / "results" / "pusht" / "clean_gd.json")]) == 0
    assert capsys.readouterr().out.startswith("python -m adajepa_mini --threads 1 compare --checkpoint")
    assert cli.main(["tables", "--help"]) == 0 and "evaluations" in capsys.readouterr().out


# ----------------------------------------------------------------------------- outputs, checked first
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A tiny dataset and a 3-step tiny-preset run made through the CLI."""
    root = tmp_path_factory.mktemp("cli")
    assert cli.main(["collect", "--out", str(root / "data"), "--trajectories", "8", "--steps", "30",
                     "--test-fraction", "0.25", "--quiet"]) == 0
    assert cli.main(["train", "--data", str(root / "data"), "--out", str(root / "run"), "--steps", "3",
                     "--preset", "tiny", "--val-windows", "16", "--no-probe", "--quiet"]) == 0
    return root


TRAIN_TINY = ["--steps", "3", "--preset", "tiny", "--val-windows", "16", "--no-probe", "--quiet"]


def test_train_refuses_an_existing_run_and_replaces_only_a_run_when_asked(small_run, tmp_path, capsys):
    run = tmp_path / "run"
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "n.md").write_text("precious")
    import shutil
    shutil.copytree(small_run / "run", run)
    before = snapshot(tmp_path)
    base = ["train", "--data", str(small_run / "data")] + TRAIN_TINY
    assert cli.main(base + ["--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "argument --out: out" in err and "already exists" in err and "--overwrite" in err
    assert cli.main(base + ["--out", str(tmp_path / "notes"), "--overwrite"]) == 2
    assert "not recognised as a run" in capsys.readouterr().err
    assert snapshot(tmp_path) == before
    assert cli.main(base + ["--out", str(run), "--overwrite", "--seed", "5"]) == 0
    assert is_run_dir(run) and (run / "model.pt").read_bytes() != (small_run / "run" / "model.pt").read_bytes()
    assert json.loads((run / "metrics.json").read_text())["train_config"]["seed"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes", "run"]          # no partial left behind
    (tmp_path / "empty").mkdir()                                                       # an empty folder is fine
    assert cli.main(base + ["--out", str(tmp_path / "empty")]) == 0 and is_run_dir(tmp_path / "empty")


def test_a_failed_overwrite_keeps_the_old_run(small_run, tmp_path, monkeypatch):
    import shutil

    import adajepa_mini.train as T
    run = tmp_path / "run"
    shutil.copytree(small_run / "run", run)
    before = snapshot(tmp_path)

    def crash(cfg, out, progress):
        (out / "model.pt").write_bytes(b"half")
        raise RuntimeError("killed")
    monkeypatch.setattr(T, "_train", crash)
    with pytest.raises(RuntimeError):
        T.train(TrainConfig(data=str(small_run / "data"), out=str(run), steps=3, preset="tiny", overwrite=True),
                progress=False)
    assert snapshot(tmp_path) == before


def test_resume_checks_come_before_training(small_run, tmp_path, capsys):
    base = ["train", "--data", str(small_run / "data"), "--out", str(tmp_path / "r"), "--resume",
            str(small_run / "run" / "last.pt")] + TRAIN_TINY[2:]
    assert cli.main(base + ["--steps", "6", "--reconstruction-weight", "1"]) == 2
    assert "argument --resume: cannot resume" in capsys.readouterr().err
    assert cli.main(base + ["--steps", "6", "--preset", "default"]) == 2
    assert "another model config" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    assert cli.main(base + ["--steps", "6"]) == 0                                       # the same config resumes


def test_train_decoder_never_replaces_a_decoder_unasked(small_run, tmp_path, capsys):
    ckpt, dec = str(small_run / "run" / "model.pt"), tmp_path / "decoder.pt"
    base = ["train-decoder", "--checkpoint", ckpt, "--out", str(dec), "--quiet"]
    assert cli.main(base) == 0 and is_decoder_file(dec)
    good = dec.read_bytes()
    assert cli.main(base + ["--epochs", "0"]) == 2 and "argument --epochs" in capsys.readouterr().err
    assert cli.main(base + ["--seed", "3"]) == 2 and "already exists" in capsys.readouterr().err
    assert dec.read_bytes() == good
    assert cli.main(base + ["--seed", "3", "--overwrite"]) == 0 and dec.read_bytes() != good
    (tmp_path / "notes.pt").write_text("precious")
    assert cli.main(["train-decoder", "--checkpoint", ckpt, "--out", str(tmp_path / "notes.pt"), "--overwrite"]) == 2
    assert "not recognised as a decoder" in capsys.readouterr().err
    assert (tmp_path / "notes.pt").read_text() == "precious"


ORACLE = ["evaluate", "--planner", "oracle", "--episodes", "1", "--seeds", "0", "--max-steps", "1", "--quiet"]


@pytest.mark.parametrize("what", ["directory", "under a file", "foreign file", "foreign png", "not json"])
def test_evaluate_refuses_an_unusable_out_before_any_episode(small_run, tmp_path, capsys, no_work, what):
    out = tmp_path / "ev.json"
    if what == "directory":
        out.mkdir()
    elif what == "under a file":
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "ev.json"
    elif what == "foreign file":
        out.write_text('{"mine": 1}')
    elif what == "foreign png":
        out.with_suffix(".png").write_text("a note")
    else:
        out = tmp_path / "ev.txt"
    _refused(ORACLE + ["--data", str(small_run / "data"), "--out", str(out)], capsys, tmp_path, "--out")


def test_evaluate_writes_a_summary_and_episode_records_and_regenerates_them(small_run, tmp_path, capsys):
    out = tmp_path / "ev.json"
    argv = ORACLE + ["--data", str(small_run / "data"), "--out", str(out)]
    assert cli.main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads(out.read_text())
    assert "episodes" not in summary and summary["episodes_file"] == "ev.episodes.json.gz"
    assert {k: summary[k] for k in ("success_rate", "n_episodes")} == {k: printed[k] for k in ("success_rate", "n_episodes")}
    config = summary["config"]   # the keys the table readers use, MPC settings flattened
    assert (config["planner"], config["max_steps"], config["episodes"], config["seeds"]) == ("oracle", 1, 1, [0])
    assert len(read_result(out, episodes=True)["episodes"]) == 1 and out.with_suffix(".png").is_file()
    assert cli.main(argv) == 0                                   # a result is regenerated in place (documented)


def test_compare_writes_its_outputs_through_the_result_files(small_run, tmp_path, tiny_world, capsys):
    _, model = tiny_world(tmp_path / "w", trajectories=8, steps=30)
    save_checkpoint(tmp_path / "m.pt", model, dataset={"path": str(tmp_path / "w" / "data")})
    out = tmp_path / "cmp.json"
    argv = ["compare", "--checkpoint", str(tmp_path / "m.pt"), "--episodes", "2", "--seeds", "0", "--max-steps", "2",
            "--cem-samples", "8", "--cem-topk", "2", "--cem-iterations", "1", "--grid", "lr_scale=1,2",
            "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["methods"]) == {"frozen", "predlast+enclast lr_scale=1.0", "predlast+enclast lr_scale=2.0"}
    summary = read_result(out)
    assert "results" not in summary and summary["command"] == "python -m adajepa_mini " + " ".join(argv)
    assert summary["config"]["cem"]["samples"] == 8 and summary["config"]["planner"] == "cem"
    assert set(read_result(out, episodes=True)["results"]) == set(printed["methods"])
    assert out.with_suffix(".md").read_text().startswith("| method |") and out.with_suffix(".png").is_file()
    assert math.isfinite(summary["methods"]["frozen"]["success_rate"])


@pytest.mark.parametrize("command", ["tables", "diagnostic"])
def test_delegated_commands_parse_their_own_arguments(command, capsys):
    """`tables` and `diagnostic` hand their arguments to their module's main; bad input is still one error line."""
    assert cli.main([command, "--help"]) == 0
    assert f"python -m adajepa_mini {command}" in capsys.readouterr().out
    bad = ["diagnostic", "--configs", "nope"] if command == "diagnostic" else ["tables", "nope"]
    assert cli.main(bad) == 2
    assert "nope" in capsys.readouterr().err
