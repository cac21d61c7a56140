"""Normalisation adaptation (norm_mode train, preset norm-only): BatchNorm statistics follow the test stream
as PyTorch's train mode would move them, per episode, without touching a weight or the base model."""
import copy
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from adajepa_mini.adaptation import AdaptConfig, Adapter, batchnorm_layers
from adajepa_mini.model import WorldModel
from adajepa_mini.mpc import collect_records

from test_adaptation import FAST, SMALL, STEP_ATOL, problems, same_state, state, transitions

TRAIN = dict(norm_mode="train")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_world):
    root = tmp_path_factory.mktemp("norm")
    ds, model = tiny_world(root, trajectories=20, steps=30)
    return root, ds, model


def reference_copy(model, momentum):
    """The reference's mechanism, literally: a copy whose encoder runs in train mode (PyTorch's BatchNorm)."""
    ref = copy.deepcopy(model)
    for bn in batchnorm_layers(ref.encoder).values():
        bn.momentum = momentum
    return ref


def buffer_frames(trs):
    """The recent buffer's one contiguous sequence of frames after these transitions."""
    return torch.from_numpy(np.stack([trs[0]["pixels"][0]] + [t["pixels"][1] for t in trs]))


def episode_stats(ad, e):
    return {k: (ad.norms.mean[k][e], ad.norms.var[k][e]) for k in ad.norms.layers}


@pytest.mark.parametrize("momentum", [0.1, 1.0])
def test_norm_only_follows_pytorch_train_mode_and_changes_no_weight(setup, momentum):
    _, _, model = setup
    before = state(model)
    ad = Adapter(model, 1, AdaptConfig(preset="norm-only", norm_momentum=momentum, **TRAIN))
    ref = reference_copy(model, momentum)
    trs = transitions(7, shift="dark")
    for i, t in enumerate(trs):
        rec = ad.observe([0], [t])[0]
        assert rec["updated"] and rec["norm_moved"] and rec["param_change"] == 0.0
        ref.encoder.train()  # the reference: one train-mode forward over the buffer after each chunk
        with torch.no_grad():
            ref.trunk_features(buffer_frames(trs[max(0, i - 4):i + 1]))
        ref.encoder.eval()
        for k, bn in batchnorm_layers(ref.encoder).items():
            torch.testing.assert_close(ad.norms.mean[k][0], bn.running_mean, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(ad.norms.var[k][0], bn.running_var, rtol=1e-4, atol=1e-5)
    assert same_state(model, before)  # base weights and running statistics bit-identical
    assert not ad.params and all(torch.equal(v, dict(model.named_parameters())[k])
                                 for k, v in ad.episode_parameters(0).items())
    # planning encodes with the episode's moved statistics: the reference copy in eval mode
    pix = torch.from_numpy(np.stack([t["pixels"][1] for t in trs[-2:]]))[None]
    prop = torch.from_numpy(np.stack([t["proprio"][1] for t in trs[-2:]]))[None]
    with torch.no_grad():
        got, want, base = ad.model_for([0]).encode(pix, prop), ref.encode(pix, prop), model.encode(pix, prop)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert (got - base).abs().max() > 1e-3  # ... and not the source statistics


def test_dark_statistics_move_toward_the_dark_stream(setup):
    _, _, model = setup
    ad = Adapter(model, 1, AdaptConfig(preset="norm-only", norm_momentum=0.3, **TRAIN))
    name, bn = next(iter(batchnorm_layers(model.encoder).items()))
    seen = []
    bn.register_forward_hook(lambda m, i, o: seen.append(i[0].detach()))
    with torch.no_grad():
        model.trunk_features(buffer_frames(transitions(6, shift="dark", seed=5)))
    bn._forward_hooks.clear()
    dark_mean = seen[0].mean((0, 2, 3))
    gaps = [float((ad.norms.mean[name][0] - dark_mean).norm())]
    for t in transitions(6, shift="dark"):
        ad.observe([0], [t])
        gaps.append(float((ad.norms.mean[name][0] - dark_mean).norm()))
    assert gaps[-1] < 0.5 * gaps[0] and all(b < a for a, b in zip(gaps, gaps[1:]))


def test_batched_episodes_keep_their_own_statistics_and_match_one_by_one(setup):
    _, _, model = setup
    streams = [transitions(4), transitions(4, shift="dark"), transitions(4, shift="snp5")]
    for cfg in (AdaptConfig(preset="norm-only", norm_momentum=0.5, **TRAIN),
                AdaptConfig(preset="predlast+enclast", norm_momentum=0.5, **TRAIN, **FAST)):
        both = Adapter(model, 3, cfg)
        alone = [Adapter(model, 1, cfg) for _ in streams]
        for step in range(4):
            both.observe([0, 1, 2], [s[step] for s in streams])
            for a, s in zip(alone, streams):
                a.observe([0], [s[step]])
        for e, a in enumerate(alone):
            for k, (m, v) in episode_stats(a, 0).items():
                torch.testing.assert_close(both.norms.mean[k][e], m, rtol=1e-4, atol=1e-5)
                torch.testing.assert_close(both.norms.var[k][e], v, rtol=1e-4, atol=1e-5)
            for k, v in a.episode_tensors(0).items():
                torch.testing.assert_close(both.episode_tensors(e)[k], v, rtol=0, atol=STEP_ATOL)
        clean, dark = both.norms.mean[next(iter(both.norms.layers))][:2]
        assert (clean - dark).abs().max() > 1e-3  # the episodes' statistics really differ


def test_cache_never_serves_features_under_stale_statistics(setup):
    _, _, model = setup
    ad = Adapter(model, 2, AdaptConfig(preset="norm-only", norm_momentum=1.0, **TRAIN))
    frame = transitions(1, shift="dark")[0]["pixels"][1]
    pair = np.stack([frame, frame])
    source = ad.features(pair, [0, 1]).clone()
    torch.testing.assert_close(source[0], model.trunk_features(torch.from_numpy(frame)).detach())
    ad.observe([0], [transitions(1, shift="dark", seed=3)[0]])  # only episode 0's statistics move
    after = ad.features(pair, [0, 1])
    assert (after[0] - source[0]).abs().max() > 1e-3 and torch.equal(after[1], source[1])
    ad.norms.reset(0)  # source statistics back: the features are the source's again
    torch.testing.assert_close(ad.features(pair, [0, 1])[0], source[0], rtol=1e-5, atol=1e-5)


def test_a_new_episode_starts_from_the_source_statistics(setup):
    _, _, model = setup
    cfg = AdaptConfig(preset="norm-only", **TRAIN)
    ad = Adapter(model, 1, cfg)
    for t in transitions(3, shift="dark"):
        ad.observe([0], [t])
    fresh = Adapter(model, 1, cfg)
    ad.norms.reset(0)
    for k, bn in batchnorm_layers(model.encoder).items():
        for a in (ad, fresh):
            assert torch.equal(a.norms.mean[k][0], bn.running_mean) and torch.equal(a.norms.var[k][0], bn.running_var)


def test_norm_init_moves_statistics_before_the_first_plan(setup):
    _, ds, model = setup
    ad = Adapter(model, 2, AdaptConfig(preset="norm-only", norm_init=True, **TRAIN))
    recs = collect_records(model, problems(ds, n=2), SMALL, adapter=ad)
    assert len(recs) == 2 and all(s.adapt["norm_moved"] for r in recs for s in r.steps)
    assert all(v == len(r.steps) + 1 for v, r in zip(ad.norms.version, recs))  # + 1: the start
    plain = Adapter(model, 2, AdaptConfig(preset="norm-only", norm_init=False, **TRAIN))
    collect_records(model, problems(ds, n=2), SMALL, adapter=plain)
    assert all(v == len(r.steps) for v, r in zip(plain.norms.version, recs))


def test_train_norm_dropout_is_active_only_during_the_step(setup):
    _, _, model = setup
    drop = WorldModel(replace(model.cfg, dropout=0.5)).eval()
    drop.load_state_dict(model.state_dict())
    trs = transitions(3, shift="dark")
    runs = []
    for flag in (True, False):
        torch.manual_seed(0)
        ad = Adapter(drop, 1, AdaptConfig(train_dropout=flag, **TRAIN, **FAST))
        assert ad.dropout is flag
        for t in trs:
            ad.observe([0], [t])
        runs.append(ad.episode_tensors(0))
        assert not any(m.training for m in drop.modules())  # back in eval mode for planning
    assert any((runs[0][k] - runs[1][k]).abs().max() > STEP_ATOL for k in runs[0])


@pytest.mark.parametrize("kw, message", [
    (dict(preset="norm-only", norm_mode="eval"), "needs norm_mode 'train'"),
    (dict(norm_mode="batch"), "valid norm modes: auto, eval, train"),
    (dict(norm_mode="eval", norm_momentum=0.3), "with norm_mode 'eval'"),
    (dict(preset="predlast+encfirst", norm_momentum=0.3), "with norm_mode 'eval'"),
    (dict(preset="frozen", norm_mode="train"), "has no effect with preset 'frozen'"),
    (dict(norm_mode="train", norm_momentum=0.0), "norm_momentum"),
    (dict(norm_mode="train", norm_prior=4.0, norm_momentum=0.3), "with norm_prior > 0"),
    (dict(preset="norm-only", norm_mode="train", pred_lr=1e-3), "with preset 'norm-only'"),
])
def test_bad_norm_settings_are_refused_clearly(kw, message):
    with pytest.raises(ValueError, match=message):
        AdaptConfig(**kw).validate()


def test_train_norm_refuses_an_adapted_trunk_and_auto_resolves(setup):
    _, _, model = setup
    with pytest.raises(ValueError, match="needs a frozen trunk"):
        Adapter(model, 1, AdaptConfig(preset="predlast+encfirst", **TRAIN))
    assert Adapter(model, 1, AdaptConfig(preset="predlast+encfirst")).norms is None  # auto: eval
    assert Adapter(model, 1, AdaptConfig()).norms is not None  # auto: train for the default preset
    group = WorldModel(replace(model.cfg, norm="group")).eval()
    assert Adapter(group, 1, AdaptConfig()).norms is None  # auto: no BatchNorm, nothing to follow
    with pytest.raises(ValueError, match="BatchNorm"):
        Adapter(group, 1, AdaptConfig(**TRAIN))


def test_cli_norm_flags(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "adajepa_mini", "evaluate", "--checkpoint",  # noqa: E731
                                     str(tmp_path / "missing.pt"), *a], capture_output=True, text=True)
    r = run("--norm-mode", "bogus")
    assert r.returncode != 0 and "auto, eval, train" in r.stderr
    r = run("--adapt", "norm-only", "--norm-mode", "eval")
    assert r.returncode != 0 and "norm_mode 'train'" in r.stderr
    r = run("--adapt", "norm-only", "--norm-mode", "train", "--norm-momentum", "2")
    assert r.returncode != 0 and "norm_momentum" in r.stderr


def test_norm_blocks_limits_which_statistics_follow(setup):
    _, _, model = setup
    ad = Adapter(model, 1, AdaptConfig(preset="norm-only", norm_momentum=1.0, norm_blocks=1, **TRAIN))
    assert set(ad.norms.layers) == {k for k in batchnorm_layers(model.encoder) if k.startswith("rb1.")}
    ref = reference_copy(model, 1.0)
    trs = transitions(2, shift="dark")
    for t in trs:
        ad.observe([0], [t])
    for k, bn in batchnorm_layers(ref.encoder).items():  # the reference in train mode only in rb1
        bn.train(k.startswith("rb1."))
    with torch.no_grad():
        ref.trunk_features(buffer_frames(trs))
    ref.eval()
    for k in ad.norms.layers:
        torch.testing.assert_close(ad.norms.mean[k][0], batchnorm_layers(ref.encoder)[k].running_mean,
                                   rtol=1e-4, atol=1e-5)
    frame = trs[-1]["pixels"][1]
    with torch.no_grad():
        torch.testing.assert_close(ad.features(frame[None], [0])[0], ref.trunk_features(torch.from_numpy(frame)),
                                   rtol=1e-4, atol=1e-4)


def test_norm_gate_follows_a_shifted_camera_and_leaves_an_ordinary_episode_alone(setup):
    model = copy.deepcopy(setup[2])  # source statistics of clean frames, as a trained model has
    for bn in batchnorm_layers(model.encoder).values():
        bn.reset_running_stats()
        bn.momentum = None  # a cumulative average
    model.encoder.train()
    with torch.no_grad():
        for seed in range(10, 16):
            model.trunk_features(buffer_frames(transitions(5, seed=seed)))
    model.eval()
    probe = Adapter(model, 2, AdaptConfig(preset="norm-only", **TRAIN))
    recs = probe.observe([0, 1], [transitions(1)[0], transitions(1, shift="dark")[0]])
    clean, dark = (r["norm_divergence"] for r in recs)
    assert dark > 2 * clean  # the dark frames' statistics are far from the source's
    gate = (clean + dark) / 2
    for cfg in (AdaptConfig(preset="norm-only", norm_gate=gate, **TRAIN),
                AdaptConfig(norm_gate=gate, **TRAIN, **FAST)):
        ad = Adapter(model, 2, cfg)
        for a, b in zip(transitions(3), transitions(3, shift="dark")):
            recs = ad.observe([0, 1], [a, b])
        assert [r["norm_moved"] for r in recs] == [False, True] and ad.norms.version == [0, 3]
        for k, bn in batchnorm_layers(model.encoder).items():  # the ordinary episode keeps the source's
            assert torch.equal(ad.norms.mean[k][0], bn.running_mean)
    # held back, the weight update sees the episode's own (source) statistics: as eval norm does
    ev = Adapter(model, 1, AdaptConfig(norm_mode="eval", **FAST))
    held = Adapter(model, 1, AdaptConfig(norm_gate=gate, **TRAIN, **FAST))
    for t in transitions(2):
        ev.observe([0], [t])
        held.observe([0], [t])
    for k, v in ev.episode_tensors(0).items():
        torch.testing.assert_close(held.episode_tensors(0)[k], v, rtol=0, atol=STEP_ATOL)
