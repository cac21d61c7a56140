"""Hostile input at the library boundary (issue 16): env kwargs / reset / step, checkpoints, datasets,
output paths and the collect config are checked before any work, with one clear message."""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import adajepa_mini  # noqa: F401  (registers the gymnasium ids)
from adajepa_mini import data as D
from adajepa_mini import storage as S
from adajepa_mini.checkpoint import CheckpointError, load_checkpoint, load_verified, read_checkpoint, torch_file_format
from adajepa_mini.cli import main as cli_main
from adajepa_mini.envs import (ENV_IDS, IMAGE_SIZE_RANGE, SHIFT_LEVEL_RANGES, STATE_FIELDS, STATE_RANGES, PointMazeEnv,
                               PushObjEnv, check_state)

NAN, INF = float("nan"), float("inf")
SHIPPED = Path(adajepa_mini.__file__).parent / "checkpoints"
GOOD_STATE = np.array([100.0, 120.0, 300.0, 310.0, 1.0, 0.0, 0.0])


def _make(entry, **kwargs):
    return gym.make(ENV_IDS["pushobj"], **kwargs) if entry == "gym.make" else PushObjEnv(**kwargs)


# ------------------------------------------------------------------------------ env: constructor kwargs
BAD_KWARGS = [
    ({"shape": "hexagon"}, "valid shapes: T, L, Z"),
    ({"shape": ["T"]}, "valid shapes: T, L, Z"),
    ({"shift": "fog"}, "valid shifts: None, blur"),
    ({"image_size": 4}, r"image_size must be an integer in \[8, 1024\], got 4"),
    ({"image_size": 10**6}, r"image_size must be an integer in \[8, 1024\], got 1000000"),
    ({"image_size": 64.0}, r"image_size must be an integer in \[8, 1024\], got 64.0"),
    ({"image_size": True}, r"image_size must be an integer"),
    ({"image_size": NAN}, r"image_size must be an integer"),
    ({"shift": "blur", "shift_level": 1e9}, r"shift_level for 'blur' must be a finite number in \[0, 16\], got 1000000000.0"),
    ({"shift": "blur", "shift_level": -1.0}, r"shift_level for 'blur' .*\[0, 16\]"),
    ({"shift": "blur", "shift_level": INF}, r"shift_level for 'blur' .*got inf"),
    ({"shift": "snp1", "shift_level": 0.6}, r"shift_level for 'snp1' .*\[0, 0.5\]"),
    ({"shift": "snp5", "shift_level": NAN}, r"shift_level for 'snp5' .*got nan"),
    ({"shift": "dark", "shift_level": 1.5}, r"shift_level for 'dark' .*\[0, 1\]"),
    ({"shift": "dark", "shift_level": -0.1}, r"shift_level for 'dark' .*\[0, 1\]"),
    ({"shift": "dark", "shift_level": "0.5"}, r"shift_level for 'dark' must be a finite number"),
    ({"shift": None, "shift_level": 2.0}, "needs a pixel shift"),
    ({"shift": "red_block", "shift_level": 0.5}, "needs a pixel shift"),
    ({"render_mode": "video"}, "valid: None, 'rgb_array'"),
    ({"contact_friction": -0.1}, r"contact_friction must be a finite number in \[0, 2\], got -0.1"),
    ({"contact_friction": NAN}, r"contact_friction must be a finite number in \[0, 2\], got nan"),
    ({"contact_friction": "1"}, r"contact_friction must be a finite number"),
    ({"inertia": "pymunk"}, "inertia: unknown inertia model 'pymunk'; valid inertia models: true, lineage"),
]


@pytest.mark.filterwarnings("ignore:.*render_mode")   # gym.make warns before the env refuses
@pytest.mark.parametrize("entry", ["PushObjEnv", "gym.make"])
@pytest.mark.parametrize("kwargs,match", BAD_KWARGS, ids=[str(k) for k, _ in BAD_KWARGS])
def test_bad_env_kwargs_are_refused_at_construction(entry, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _make(entry, **kwargs)


@pytest.mark.parametrize("shift", list(SHIFT_LEVEL_RANGES))
@pytest.mark.parametrize("end", [0, 1])
def test_shift_level_range_ends_render(shift, end):
    level = SHIFT_LEVEL_RANGES[shift][end]
    obs, _ = PushObjEnv(shift=shift, shift_level=level).reset(seed=0, options={"state": GOOD_STATE})
    assert obs["pixels"].shape == (64, 64, 3)


@pytest.mark.parametrize("size", IMAGE_SIZE_RANGE)
def test_image_size_range_ends_render(size):
    obs, _ = PushObjEnv(image_size=size).reset(seed=0)
    assert obs["pixels"].shape == (size, size, 3)


def test_cli_evaluate_refuses_an_absurd_blur_level_before_work(capsys):
    assert cli_main(["evaluate", "--planner", "oracle", "--shift", "blur", "--shift-level", "1e9"]) == 2
    assert "shift_level for 'blur' must be a finite number in [0, 16]" in capsys.readouterr().err


# -------------------------------------------------------------------------------------- env: actions
BAD_ACTIONS = [([NAN, 0.0], "finite"), ([0.0, INF], "finite"), ([-INF, NAN], "finite"), ([NAN], "2 numbers"),
               ([0.1, 0.2, 0.3], "2 numbers"), ("left", "2 finite numbers"), (None, "2 numbers")]


@pytest.mark.parametrize("entry", ["step", "simulate", "gym.make step"])
@pytest.mark.parametrize("action,match", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_bad_actions_are_refused_and_do_not_poison_the_state(entry, action, match):
    env = _make("gym.make" if entry.startswith("gym") else "class", shape="T")
    env.reset(seed=0, options={"state": GOOD_STATE})
    sim = env.unwrapped
    before = sim.get_state()
    with pytest.raises(ValueError, match=f"action must be {match}"):
        sim.simulate(action) if entry == "simulate" else env.step(action)
    np.testing.assert_array_equal(sim.get_state(), before)
    _, _, _, _, info = env.step(np.array([0.3, 0.0], np.float32))   # the env goes on as if nothing happened
    assert np.all(np.isfinite(info["state"])) and info["state"][0] > before[0] + 5


def test_finite_out_of_range_actions_are_clipped_to_the_action_space():
    def end(action):
        env = PushObjEnv("T")
        env.reset(seed=0, options={"state": GOOD_STATE})
        return env.step(np.asarray(action))[4]["state"]
    np.testing.assert_array_equal(end([7.0, -1e30]), end([1.0, -1.0]))


# --------------------------------------------------------------------------------- env: reset states
def _with(field, value):
    s = GOOD_STATE.copy()
    s[STATE_FIELDS.index(field)] = value
    return s


BAD_STATES = [
    (_with("agent_x", NAN), r"agent_x must be a finite number in \[0, 512\], got nan"),
    (_with("block_angle", INF), r"block_angle must be a finite number in \[-1000, 1000\], got inf"),
    (_with("agent_y", -INF), r"agent_y must be a finite number"),
    (_with("agent_x", 1e6), r"agent_x must be a finite number in \[0, 512\], got 1000000.0"),
    (_with("block_y", -1000.0), r"block_y must be a finite number in \[-256, 768\]"),
    (_with("agent_vx", 1e5), r"agent_vx must be a finite number in \[-10000, 10000\]"),
    (GOOD_STATE[:6], r"must have shape \(7,\)"),
    (np.stack([GOOD_STATE, GOOD_STATE]), r"must have shape \(7,\)"),
    ("abc", "must be 7 numbers"),
    ([[1, 2], [3]], "must be 7 numbers"),
]


@pytest.mark.parametrize("entry,key", [("PushObjEnv", "state"), ("PushObjEnv", "goal_state"), ("gym.make", "state"),
                                       ("gym.make", "goal_state"), ("set_state", "state")])
@pytest.mark.parametrize("state,match", BAD_STATES, ids=[m.split(" ")[0] for _, m in BAD_STATES])
def test_bad_reset_and_goal_states_are_refused_before_anything_changes(entry, key, state, match):
    env = _make("class" if entry == "set_state" else entry, shape="L")
    env.reset(seed=0, options={"state": GOOD_STATE, "goal_state": GOOD_STATE})
    sim = env.unwrapped
    before = sim.get_state()
    with pytest.raises(ValueError, match=match):
        if entry == "set_state":
            sim.set_state(state)
        else:
            env.reset(seed=1, options={key: state})
    np.testing.assert_array_equal(sim.get_state(), before)
    np.testing.assert_array_equal(sim.goal_state, GOOD_STATE)


@pytest.mark.parametrize("make_env,state", [(PushObjEnv, GOOD_STATE), (PointMazeEnv, np.array([-2.5, -2.5, 0.0, 0.0]))],
                         ids=["pushobj", "pointmaze"])
def test_bad_reset_options_are_refused(make_env, state):
    """Both envs name an unknown reset option and refuse options that are not a dict."""
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) 'sate'; valid: state, goal_state"):
        make_env().reset(seed=0, options={"sate": state})
    with pytest.raises(ValueError, match="reset options must be a dict"):
        make_env().reset(seed=0, options=[state])


def test_state_range_ends_are_accepted_and_goal_is_a_copy():
    lo = np.array([STATE_RANGES[f][0] for f in STATE_FIELDS])
    hi = np.array([STATE_RANGES[f][1] for f in STATE_FIELDS])
    for s in (lo, hi):
        np.testing.assert_array_equal(check_state(s), s)
    env = PushObjEnv()
    goal = GOOD_STATE.copy()
    env.reset(seed=0, options={"goal_state": goal})
    goal[0] = -5.0
    assert env.goal_state[0] == GOOD_STATE[0]


@pytest.mark.parametrize("npz", sorted(SHIPPED.glob("*_test.npz")), ids=lambda p: p.name)
def test_every_recorded_state_is_inside_the_state_ranges(npz):
    states = np.load(npz)["states"].reshape(-1, 7)
    lo = np.array([STATE_RANGES[f][0] for f in STATE_FIELDS])
    hi = np.array([STATE_RANGES[f][1] for f in STATE_FIELDS])
    assert np.all((states >= lo) & (states <= hi))
    check_state(states[np.argmax(np.abs(states[:, 2]))])   # the most extreme block position passes the check


# -------------------------------------------------------------------------------------- checkpoints
def _corrupt_inside(src: Path, dst: Path, seed: int) -> Path:
    """5,000 random bytes written inside a copy (same size)."""
    data = bytearray(src.read_bytes())
    rng = np.random.default_rng(seed)
    off = int(rng.integers(len(data) // 4, len(data) - 6000))
    data[off:off + 5000] = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))
    assert dst.stat().st_size == src.stat().st_size
    return dst


CORRUPTIONS = {
    "random bytes (seed 0)": lambda src, dst: _corrupt_inside(src, dst, 0),
    "random bytes (seed 1)": lambda src, dst: _corrupt_inside(src, dst, 1),
    "truncated": lambda src, dst: dst.write_bytes(src.read_bytes()[: src.stat().st_size // 2]),
    "empty": lambda src, dst: dst.write_bytes(b""),
    "text": lambda src, dst: dst.write_text("not a checkpoint"),
}
LOADERS = {"load_checkpoint": lambda p: load_checkpoint(p), "read_checkpoint": read_checkpoint,
           "load_verified (decoder)": lambda p: load_verified(p, "decoder")}


@pytest.mark.parametrize("loader", list(LOADERS))
@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_corrupted_checkpoints_are_refused_naming_the_file(tmp_path, loader, corruption):
    src = SHIPPED / ("pusht_decoder.pt" if "decoder" in loader else "pusht.pt")
    bad = tmp_path / "bad.pt"
    CORRUPTIONS[corruption](src, bad)
    with pytest.raises(CheckpointError, match=f"{bad}.*(corrupt|not a torch file)"):
        LOADERS[loader](bad)


def test_torch_alone_would_load_the_damaged_checkpoint(tmp_path):
    """The case the CRC check exists for: torch's reader skips it and returns garbage weights."""
    bad = _corrupt_inside(SHIPPED / "pusht.pt", tmp_path / "bad.pt", 0)
    torch.load(bad, map_location="cpu", weights_only=True)   # no error from torch
    with pytest.raises(CheckpointError, match="fails the CRC-32 check"):
        load_checkpoint(bad)


@pytest.mark.parametrize("where", ["state_dict", "optimizer"])
@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path, where, value):
    payload = torch.load(SHIPPED / "pusht.pt", map_location="cpu", weights_only=True)
    name = next(k for k, v in payload["state_dict"].items() if v.is_floating_point())
    if where == "state_dict":
        payload["state_dict"][name].view(-1)[3] = value
        expect = name
    else:
        payload["optimizer"] = {"state": {0: {"exp_avg": torch.tensor([1.0, value])}}}
        expect = "optimizer['state'][0]['exp_avg']"
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=rf"{tmp_path / 'nan.pt'} holds non-finite .* in .*{expect.replace('[', '.').replace(']', '.')}"):
        load_checkpoint(tmp_path / "nan.pt")


def test_cli_evaluate_refuses_a_damaged_checkpoint(tmp_path, capsys):
    bad = _corrupt_inside(SHIPPED / "pusht.pt", tmp_path / "bad.pt", 0)
    assert cli_main(["evaluate", "--checkpoint", str(bad), "--episodes", "1", "--seeds", "0", "--quiet"]) == 2
    assert "fails the CRC-32 check" in capsys.readouterr().err


def test_shipped_files_verify_and_are_recognised():
    for p in sorted(SHIPPED.glob("*.pt")):
        load_verified(p)
        assert torch_file_format(p) == ("adajepa_mini.decoder" if "decoder" in p.name else "adajepa_mini.checkpoint")
    assert torch_file_format(SHIPPED / "pusht.json") is None


# ----------------------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("val") / "ds"
    D.collect(D.CollectConfig(out=str(out), shapes=("T", "L"), trajectories=8, steps=20, seed=2, test_fraction=0.25),
              progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_meta(ds: Path, fn) -> None:
    meta = json.loads((ds / "meta.json").read_text())
    fn(meta)
    (ds / "meta.json").write_text(json.dumps(meta))


def _drop_checksums(meta):
    for v in meta["files"].values():
        v.pop("crc32")


def _overwrite_bytes(ds: Path, name: str, n: int = 64) -> None:
    f = ds / name
    data = bytearray(f.read_bytes())
    data[-n:] = bytes(np.random.default_rng(0).integers(0, 256, n, dtype=np.uint8))
    f.write_bytes(bytes(data))


def _nan_in_states(ds: Path, split: str = "train") -> None:
    arr = np.load(ds / f"{split}_states.npy")
    arr[1, 3, 2] = np.nan
    np.save(ds / f"{split}_states.npy", arr)


DATASET_FAULTS = {
    "frames bytes changed": (lambda d: _overwrite_bytes(d, "train_frames.npy"), r"train_frames.npy is corrupt: its CRC-32"),
    "states bytes changed": (lambda d: _overwrite_bytes(d, "train_states.npy"), r"train_states.npy is corrupt: its CRC-32"),
    "actions truncated": (lambda d: (d / "train_actions.npy").write_bytes((d / "train_actions.npy").read_bytes()[:-40]),
                          r"train_actions.npy is corrupt: \d+ bytes where its header needs \d+ \(truncated\)"),
    "frames extended": (lambda d: (d / "train_frames.npy").write_bytes((d / "train_frames.npy").read_bytes() + b"x"),
                        r"train_frames.npy is corrupt: .*\(extra bytes\)"),
    "header damaged": (lambda d: (d / "test_states.npy").write_bytes(
        (d / "test_states.npy").read_bytes()[:60] + b"\x82\xff" + (d / "test_states.npy").read_bytes()[62:]),
        r"test_states.npy is missing or corrupt"),
    "header claims another shape": (lambda d: (d / "train_contacts.npy").write_bytes(
        (d / "train_contacts.npy").read_bytes().replace(b"(6, 20)", b"(9, 99)")), r"train_contacts.npy has shape \(9, 99\)"),
    "contacts missing": (lambda d: (d / "test_contacts.npy").unlink(), r"test_contacts.npy is missing or corrupt"),
    "NaN states (old dataset, no checksums)": (lambda d: (_edit_meta(d, _drop_checksums), _nan_in_states(d)),
                                               r"train_states.npy holds NaN or inf \(first in trajectory 1\)"),
    "NaN states (checksum updated)": (lambda d: (_nan_in_states(d), _edit_meta(
        d, lambda m: m["files"]["train_states.npy"].update(crc32=D.array_crc32(np.load(d / "train_states.npy"))))),
        r"train_states.npy holds NaN or inf"),
    "shape list too short": (lambda d: _edit_meta(d, lambda m: m["splits"]["train"]["shapes"].pop()),
                             r"train split\) does not fit together"),
    "unknown shape name": (lambda d: _edit_meta(d, lambda m: m["splits"]["train"]["shapes"].__setitem__(0, "Q")),
                           r"names unknown shapes \['Q'\]"),
    "NaN statistics": (lambda d: _edit_meta(d, lambda m: m["stats"]["proprio_std"].__setitem__(0, NAN)),
                       r"meta.json has bad proprio statistics"),
    "files entry missing": (lambda d: _edit_meta(d, lambda m: m.pop("files")), r"meta.json is corrupt: it lacks .*'files'"),
    "meta not an object": (lambda d: (d / "meta.json").write_text("[1, 2]"), r"is not a adajepa_mini.dataset v1 dataset"),
}
DATASET_LOADERS = {"load_dataset": lambda p: D.load_dataset(p), "load_dataset(mmap)": lambda p: D.load_dataset(p, mmap=True),
                   "load_goal_split": lambda p: D.load_goal_split(p)}


@pytest.mark.parametrize("loader", list(DATASET_LOADERS))
@pytest.mark.parametrize("fault", list(DATASET_FAULTS))
def test_damaged_datasets_are_refused_naming_the_file(small_dataset, tmp_path, loader, fault):
    damage, match = DATASET_FAULTS[fault]
    if loader != "load_dataset" and fault == "frames bytes changed":
        pytest.skip("with mmap (as load_goal_split loads) the frames are mapped, not read: no checksum (documented)")
    bad = _copy(small_dataset, tmp_path / "bad")
    damage(bad)
    with pytest.raises(D.DatasetError, match=match):
        DATASET_LOADERS[loader](bad)


def test_datasets_without_checksums_still_load(small_dataset, tmp_path):
    old = _copy(small_dataset, tmp_path / "old")
    _edit_meta(old, _drop_checksums)
    a, b = D.load_dataset(old), D.load_dataset(small_dataset)
    np.testing.assert_array_equal(a["train"].frames, b["train"].frames)


NPZ_FAULTS = {
    "bytes changed": (lambda f: f.write_bytes(f.read_bytes()[:2000] + bytes(500) + f.read_bytes()[2500:]),
                      "is missing, corrupt or not a states split"),
    "truncated": (lambda f: f.write_bytes(f.read_bytes()[:-300]), "is missing, corrupt or not a states split"),
    "NaN states": (lambda f: _rewrite_npz(f, states=lambda s: np.where(np.arange(s.size).reshape(s.shape) == 9, np.nan, s)),
                   "states must be finite"),
    "shape list too long": (lambda f: _rewrite_npz(f, shapes=lambda s: np.append(s, "T")), "does not fit together"),
    "unknown shape": (lambda f: _rewrite_npz(f, shapes=lambda s: np.full_like(s, "Q")), r"unknown shapes \['Q'\]"),
}


def _rewrite_npz(f: Path, **edits) -> None:
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    for k, fn in edits.items():
        arrays[k] = fn(arrays[k])
    np.savez_compressed(f, **arrays)


@pytest.mark.parametrize("fault", list(NPZ_FAULTS))
def test_damaged_states_only_splits_are_refused(tmp_path, fault):
    f = tmp_path / "goals.npz"
    shutil.copy(SHIPPED / "pusht_test.npz", f)
    damage, match = NPZ_FAULTS[fault]
    damage(f)
    with pytest.raises(D.DatasetError, match=match):
        D.load_goal_split(f)


# ------------------------------------------------------------------------------------- output paths
def _unwritable_dir(tmp_path: Path) -> Path:
    """A directory this process cannot write in: a 0555 one, or (as root, who ignores modes) /sys."""
    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o555)
        return d
    if not os.access("/sys", os.F_OK) or subprocess.run(["touch", "/sys/adajepa_probe"], capture_output=True).returncode == 0:
        pytest.skip("no unwritable directory available to root here")
    return Path("/sys")


def _layout(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "plain.txt").write_text("a user's file")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.md").write_text("a user's notes")
    os.symlink(tmp_path / "notes", tmp_path / "link")
    return {"plain": tmp_path / "plain.txt", "notes": tmp_path / "notes", "link": tmp_path / "link"}


OUTPUT_CASES = [
    # (path, kind, overwrite, error, match)
    ("plain/out", "file", True, S.OutputPathError, "is a file, not a directory, so nothing can be written under it"),
    ("plain/a/b", "directory", True, S.OutputPathError, "is a file, not a directory, so nothing can be written under it"),
    ("notes", "file", True, S.OutputPathError, "is a directory; give the path of a"),
    ("plain", "directory", True, S.OutputPathError, "is a file, not a"),
    ("notes", "directory", False, S.OutputExistsError, "already exists; pass overwrite=True"),
    ("plain", "file", False, S.OutputExistsError, "already exists; pass overwrite=True"),
    ("notes", "directory", True, S.OutputPathError, "was not written by adajepa-mini"),
    ("plain", "file", True, S.OutputPathError, "was not written by adajepa-mini"),
    ("link", "directory", True, S.OutputPathError, "is a symbolic link"),
    ("", "file", False, S.OutputPathError, "must be a path"),
    ("ro/x.json", "file", False, S.OutputPathError, "cannot write in"),
    ("ro/new/deeper", "directory", False, S.OutputPathError, "cannot write in"),
]


@pytest.mark.parametrize("rel,kind,overwrite,error,match", OUTPUT_CASES,
                         ids=[f"{r or 'empty'}-{k}-{'ow' if o else 'no-ow'}" for r, k, o, _, _ in OUTPUT_CASES])
def test_check_writable_output_refuses_before_work(tmp_path, rel, kind, overwrite, error, match):
    paths = _layout(tmp_path)
    if rel.startswith("ro/"):
        target = _unwritable_dir(tmp_path) / rel[3:]
    else:
        head = rel.split("/")[0]
        target = "" if not rel else paths[head].joinpath(*rel.split("/")[1:]) if head in paths else tmp_path / rel
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(error, match=match):
        S.check_writable_output(target, kind, overwrite, is_ours=lambda p: False, what="thing")
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "notes" / "todo.md").read_text() == "a user's notes"


def test_output_errors_are_value_errors_and_existing_ones_also_file_exists_errors():
    assert issubclass(S.OutputPathError, ValueError)
    assert issubclass(S.OutputExistsError, FileExistsError) and issubclass(S.OutputExistsError, S.OutputPathError)


@pytest.mark.parametrize("kind", S.OUTPUT_KINDS)
def test_check_writable_output_accepts_new_and_own_outputs(tmp_path, kind):
    assert S.check_writable_output(tmp_path / "new" / "deeper", kind) == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()                  # nothing is created by the check
    own = tmp_path / "own"
    own.mkdir() if kind == "directory" else own.write_text("x")
    S.check_writable_output(own, kind, overwrite=True, is_ours=lambda p: p == own)
    with pytest.raises(S.OutputPathError, match="not recognised as a"):
        S.check_writable_output(own, kind, overwrite=True)   # no recogniser: nothing existing is replaced


# ---------------------------------------------------------------------------- collect: config and output
COLLECT_BAD = [
    ("trajectories", 0, r"trajectories must be an integer in \[1, 100000\], got 0"),
    ("trajectories", -3, r"trajectories must be an integer in \[1, 100000\], got -3"),
    ("trajectories", 10**9, r"trajectories must be an integer in \[1, 100000\]"),
    ("trajectories", 2.5, r"trajectories must be an integer"),
    ("trajectories", NAN, r"trajectories must be an integer"),
    ("trajectories", True, r"trajectories must be an integer"),
    ("trajectories", "10", r"trajectories must be an integer"),
    ("steps", 14, r"steps must be an integer in \[15, 10000\], got 14"),
    ("steps", 0, r"steps must be an integer in \[15, 10000\]"),
    ("steps", 10**7, r"steps must be an integer in \[15, 10000\]"),
    ("image_size", 7, r"image_size must be an integer in \[8, 1024\], got 7"),
    ("image_size", 4096, r"image_size must be an integer in \[8, 1024\], got 4096"),
    ("seed", -1, r"seed must be an integer in \[0, 9223372036854775807\], got -1"),
    ("seed", 2**64, r"seed must be an integer in \[0, "),
    ("seed", 1.5, r"seed must be an integer"),
    ("test_fraction", -0.1, r"test_fraction must be a finite number in \[0, 1\), got -0.1"),
    ("test_fraction", 1.0, r"test_fraction must be a finite number in \[0, 1\), got 1.0"),
    ("test_fraction", NAN, r"test_fraction must be a finite number in \[0, 1\), got nan"),
    ("test_fraction", INF, r"test_fraction must be a finite number"),
    ("test_fraction", 0.9, r"test_fraction 0.9 holds out all 4 trajectories"),
    ("shapes", (), r"shapes must name at least one shape \(valid shapes: T, L"),
    ("shapes", ("T", "T"), r"shapes lists 'T' more than once"),
    ("shapes", ("T", "Q"), r"shapes: unknown shape 'Q'; valid shapes: T, L"),
    ("shapes", "T", r"shapes must be a list of shapes"),
    ("shapes", (1,), r"shapes: unknown shape 1"),
    ("shapes", None, r"shapes must be a list of shapes"),
    ("env", "atari", r"unknown env 'atari'; valid envs: pushobj"),
    ("out", "", r"out must be a directory path"),
    ("out", None, r"out must be a directory path"),
    ("policy.push_prob", 1.5, r"policy.push_prob must be a finite number in \[0, 1\], got 1.5"),
    ("policy.push_prob", NAN, r"policy.push_prob must be a finite number in \[0, 1\], got nan"),
    ("policy.noise", -1.0, r"policy.noise must be a finite number in \[0, 1\]"),
    ("policy.wander_std", INF, r"policy.wander_std must be a finite number in \[0, 1\]"),
    ("policy.push_speed", (0.3, 0.1), r"policy.push_speed must be a \(low, high\) pair with low <= high"),
    ("policy.push_speed", (0.1,), r"policy.push_speed must be a \(low, high\) pair"),
    ("policy.segment", (0, 5), r"policy.segment must be an integer in \[1, 10000\], got 0"),
    ("policy.segment", (5.5, 6), r"policy.segment must be an integer"),
    ("frames", None, r"= 115.6 GiB of frames exceeds the 8 GiB limit"),
    ("contact_friction", 2.5, r"contact_friction must be a finite number in \[0, 2\], got 2.5"),
    ("inertia", "false", "inertia: unknown inertia model 'false'; valid inertia models: true, lineage"),
]


def _bad_config(tmp_path: Path, option: str, value) -> D.CollectConfig:
    cfg = D.CollectConfig(out=str(tmp_path / "ds"), trajectories=4, steps=20, test_fraction=0.25)
    if option == "frames":
        cfg.trajectories, cfg.steps, cfg.image_size = 100_000, 100, 64
    elif option.startswith("policy."):
        setattr(cfg.policy, option.split(".")[1], value)
    else:
        setattr(cfg, option, value)
    return cfg


@pytest.fixture
def rollouts(monkeypatch):
    """Counts the trajectories collect rolls out (a spy around the real rollout)."""
    calls = []
    real = D.rollout

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)
    monkeypatch.setattr(D, "rollout", spy)
    return calls


@pytest.mark.parametrize("entry", ["validate", "collect"])
@pytest.mark.parametrize("option,value,match", COLLECT_BAD, ids=[f"{o}={v!r}" for o, v, _ in COLLECT_BAD])
def test_bad_collect_config_is_refused_before_work(tmp_path, rollouts, entry, option, value, match):
    cfg = _bad_config(tmp_path, option, value)
    with pytest.raises(ValueError, match=match):
        cfg.validate() if entry == "validate" else D.collect(cfg, progress=False)
    assert rollouts == [] and not (tmp_path / "ds").exists()


CLI_BAD = [(["--trajectories", "0"], "trajectories must be an integer in [1, 100000], got 0"),
           (["--steps", "100000"], "steps must be an integer in [15, 10000]"),
           (["--image-size", "5000"], "image_size must be an integer in [8, 1024]"),
           (["--seed", "-4"], "seed must be an integer in [0, "),
           (["--test-fraction", "nan"], "argument --test-fraction: 'nan' is not a finite number"),
           (["--test-fraction", "1"], "test_fraction must be a finite number in [0, 1)"),
           (["--shapes", "T,T"], "argument --shapes: 'T,T' lists T more than once"),
           (["--shapes", ","], "argument --shapes: ',' is not a comma-separated list"),
           (["--shapes", "T,hexagon"], "unknown shape 'hexagon'; valid shapes: T, L"),
           (["--push-prob", "-0.5"], "policy.push_prob must be a finite number in [0, 1], got -0.5"),
           (["--contact-friction", "-1"], "contact_friction must be a finite number in [0, 2], got -1.0"),
           (["--inertia", "heavy"], "valid inertia models: true, lineage")]


@pytest.mark.parametrize("args,message", CLI_BAD, ids=[" ".join(a) for a, _ in CLI_BAD])
def test_cli_collect_refuses_bad_options_with_a_message(tmp_path, capsys, rollouts, args, message):
    assert cli_main(["collect", "--out", str(tmp_path / "ds"), "--quiet", *args]) == 2
    assert message in capsys.readouterr().err
    assert rollouts == []


@pytest.mark.parametrize("entry", ["collect", "cli"])
@pytest.mark.parametrize("what", ["notes folder", "plain file", "empty folder"])
def test_collect_overwrite_replaces_only_datasets_and_refuses_before_work(tmp_path, capsys, rollouts, entry, what):
    out = tmp_path / "target"
    if what == "plain file":
        out.write_text("precious")
    else:
        out.mkdir()
        if what == "notes folder":
            (out / "notes.md").write_text("precious")
    snapshot = sorted((str(p), p.read_bytes() if p.is_file() else b"") for p in tmp_path.rglob("*"))
    refusal = "is a file, not a dataset directory" if what == "plain file" else "was not written by adajepa-mini"
    if entry == "collect":
        with pytest.raises(ValueError, match=refusal):
            D.collect(D.CollectConfig(out=str(out), trajectories=4, steps=20, test_fraction=0.0, overwrite=True), progress=False)
    else:
        argv = ["collect", "--out", str(out), "--trajectories", "4", "--steps", "20", "--test-fraction", "0", "--overwrite", "--quiet"]
        assert cli_main(argv) == 2
        assert re.search(refusal, capsys.readouterr().err)
    assert rollouts == []
    assert sorted((str(p), p.read_bytes() if p.is_file() else b"") for p in tmp_path.rglob("*")) == snapshot


def test_collect_refuses_an_existing_dataset_before_collecting_and_replaces_it_when_asked(tmp_path, rollouts):
    out = tmp_path / "ds"
    D.collect(D.CollectConfig(out=str(out), trajectories=3, steps=20, test_fraction=0.0, seed=1), progress=False)
    assert len(rollouts) == 3
    with pytest.raises(FileExistsError, match="already exists"):
        D.collect(D.CollectConfig(out=str(out), trajectories=5, steps=20, test_fraction=0.0), progress=False)
    assert len(rollouts) == 3                                   # refused before any trajectory
    D.collect(D.CollectConfig(out=str(out), trajectories=5, steps=20, test_fraction=0.0, overwrite=True), progress=False)
    assert D.load_dataset(out).meta["summary"]["trajectories"] == 5
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]         # no partial or old copy left behind


# ---------------------------------------------------------------------------------- partial outputs
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _partial(parent: Path, name: str, tag: str, pid: int, host: str | None = None, is_dir: bool = True) -> Path:
    host = host or S._host()
    p = parent / f".{name}.{tag}.{host}.{pid}.abc12345"
    if is_dir:
        p.mkdir()
        (p / "big.npy").write_bytes(b"x" * 1000)
    else:
        p.write_bytes(b"x" * 1000)
    return p


def test_stale_partials_of_dead_writers_are_cleaned_and_others_kept(tmp_path, rollouts):
    dead = _dead_pid()
    stale = [_partial(tmp_path, "ds", S.PARTIAL_TAG, dead), _partial(tmp_path, "other", S.PARTIAL_TAG, dead),
             _partial(tmp_path, "model.pt", S.PARTIAL_TAG, dead, is_dir=False)]
    kept = [_partial(tmp_path, "ds", S.PARTIAL_TAG, os.getpid()),                   # a live writer
            _partial(tmp_path, "ds", S.PARTIAL_TAG, dead, host="elsewhere"),         # another machine's
            tmp_path / ".ds.partial-legacy1"]                                        # no PID: cannot judge
    kept[-1].mkdir()
    D.collect(D.CollectConfig(out=str(tmp_path / "ds"), trajectories=2, steps=20, test_fraction=0.0), progress=False)
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in kept)


def test_a_swap_killed_midway_gets_its_old_copy_back(tmp_path):
    old = _partial(tmp_path, "ds", S.OLD_TAG, _dead_pid())
    (old / "meta.json").write_text("{}")
    S.check_writable_output(tmp_path / "other", "directory")    # any check or write beside it cleans up
    assert (tmp_path / "ds" / "meta.json").read_text() == "{}" and not old.exists()


KILL_SCRIPT = """
import sys, time
from adajepa_mini.storage import atomic_directory
with atomic_directory(sys.argv[1]) as tmp:
    (tmp / "part.npy").write_bytes(b"x" * 100_000)
    print(tmp, flush=True)
    time.sleep(120)
"""


@pytest.mark.parametrize("then", ["collect", "atomic_write_bytes"])
def test_a_hard_kill_leaves_a_recognisable_partial_that_the_next_run_removes(tmp_path, then):
    out = tmp_path / "ds"
    child = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(out)], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(Path(adajepa_mini.__file__).parents[1])})
    partial = Path(child.stdout.readline().strip())
    child.kill()
    child.wait()
    assert partial.exists() and partial.parent == tmp_path
    assert partial.name.startswith(f".ds.{S.PARTIAL_TAG}.{S._host()}.{child.pid}.")
    if then == "collect":
        D.collect(D.CollectConfig(out=str(out), trajectories=2, steps=20, test_fraction=0.0), progress=False)
    else:
        S.atomic_write_bytes(tmp_path / "x.json", b"{}")
    assert not partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == (["ds"] if then == "collect" else ["x.json"])


def test_a_failed_swap_puts_the_old_directory_back(tmp_path, monkeypatch):
    out = tmp_path / "d"
    with S.atomic_directory(out) as d:
        (d / "v").write_text("1")
    real, failed = os.replace, []

    def failing_second_rename(src, dst):   # the rename of the new copy into place fails, once
        if Path(dst) == out and not failed:
            failed.append(src)
            raise OSError("disk full")
        return real(src, dst)
    monkeypatch.setattr(S.os, "replace", failing_second_rename)
    with pytest.raises(OSError, match="disk full"):
        with S.atomic_directory(out, overwrite=True, is_ours=lambda p: True) as d:
            (d / "v").write_text("2")
    monkeypatch.setattr(S.os, "replace", real)
    assert (out / "v").read_text() == "1" and [p.name for p in tmp_path.iterdir()] == ["d"]
