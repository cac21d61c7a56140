"""Test-time adaptation: trainable sets, base weights untouched, stop-gradient, buffers, LoRA, batching, knobs."""
import copy
import json
import math
import resource
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from adajepa_mini import settings
from adajepa_mini.adaptation import PRESETS, AdaptConfig, Adapter, make_adapter_factory
from adajepa_mini.adaptation.adapter import FOLD_MIN_ROWS
from adajepa_mini.data import sample_goals
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.evaluation import iterate_evaluation
from adajepa_mini.model import MODEL_PRESETS, WorldModel
from adajepa_mini.mpc import MPCConfig, Problem, collect_records
from adajepa_mini.planning import CEMConfig, GDConfig

SMALL = MPCConfig(planner="cem", max_steps=3, cem=CEMConfig(samples=16, topk=4, iterations=2), gd=GDConfig(steps=3))
FAST = dict(pred_lr=1e-3, enc_lr=1e-3, gate=0.0)  # every selected tensor visibly moves, on every step
# A fresh Adam's first step moves a weight by lr * g / (|g| + eps): at most lr, and for |g| near eps a
# change of the gradient's reduction order (CPU-dependent: 3e-6 = 0.3% of lr seen) moves it by a visible
# fraction of lr. Weights that took "the same step" must agree to 5% of that step; a wrong or missing
# step differs by up to lr.
STEP_ATOL = 0.05 * FAST["pred_lr"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_world):
    root = tmp_path_factory.mktemp("adapt")
    ds, model = tiny_world(root, trajectories=20, steps=30)
    return root, ds, model


def problems(ds, n=3, seed=0):
    return [Problem(seed, i, g, PushObjEnv(g.shape)) for i, g in enumerate(sample_goals(ds["test"], n, seed=seed))]


def transitions(n, shift=None, seed=0):
    """n consecutive executed chunks (5 env steps each) of a random agent, as run_episodes passes them."""
    env, rng = PushObjEnv("T", shift=shift), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(n):
        acts = rng.uniform(-1, 1, (5, 2)).astype(np.float32)
        for a in acts:
            nxt, *_ = env.step(a)
        out.append({"pixels": (obs["pixels"], nxt["pixels"]), "proprio": (obs["proprio"], nxt["proprio"]),
                    "action": torch.from_numpy(acts.reshape(-1))})
        obs = nxt
    return out


def state(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def same_state(model, ref):
    return all(torch.equal(v, ref[k]) for k, v in model.state_dict().items())


def changed(adapter, model, e=0):
    base = dict(model.named_parameters())
    return {k for k, v in adapter.episode_parameters(e).items() if not torch.equal(v, base[k])}


# tiny model: one predictor block, so "first" and "last" are both blocks.0
EXPECTED = {
    "predlast+enclast": ("predictor.blocks.0.", "predictor.norm.", "encoder.proj."),
    "predfirst+enclast": ("predictor.blocks.0.", "encoder.proj."),
    "predfirstlast+enclast": ("predictor.blocks.0.", "predictor.norm.", "encoder.proj."),
    "predlast+encfirst": ("predictor.blocks.0.", "predictor.norm.", "encoder.rb1."),
    "predlast+encfrozen": ("predictor.blocks.0.", "predictor.norm."),
    "predhead+encfrozen": ("predictor.head.",),
    "predhead+enclast": ("predictor.head.", "encoder.proj."),
}


@pytest.mark.parametrize("preset", sorted(EXPECTED) + ["lora", "custom"])
def test_only_selected_parameters_change(setup, preset):
    _, _, model = setup
    custom = ("predictor.head.*", "action_encoder.*") if preset == "custom" else ()  # patterns only for custom
    cfg = AdaptConfig(preset=preset, custom=custom, **FAST)
    ad = Adapter(model, 2, cfg)
    ad.observe([0, 1], transitions(1) * 2)
    diff = changed(ad, model)
    assert diff, "an update must change something"
    if preset == "lora":
        assert all(k.endswith((".lora_A", ".lora_B")) for k in ad.params)
        linears = {f"{n}.weight" for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)
                   and n.startswith(("encoder.", "predictor."))}
        assert diff <= linears and any(k.startswith("encoder.") for k in diff) and any(
            k.startswith("predictor.") for k in diff)
        return
    prefixes = ("predictor.head.", "action_encoder.") if preset == "custom" else EXPECTED[preset]
    assert all(k.startswith(prefixes) for k in diff), sorted(diff)
    for p in prefixes:  # every part of the preset moved
        assert any(k.startswith(p) for k in diff), p
    assert changed(ad, model, 1) == diff  # the second episode adapted on the same data alike


def test_frozen_preset_has_no_adapter_and_adapts_nothing(setup):
    _, _, model = setup
    assert make_adapter_factory(AdaptConfig(preset="frozen")) is None
    ad = Adapter(model, 1, AdaptConfig(preset="frozen"))
    rec = ad.observe([0], transitions(1))[0]
    assert not ad.params and not rec["updated"] and rec["loss_after"] == rec["loss_before"] and not changed(ad, model)


@pytest.mark.parametrize("preset", ["predlast+enclast", "lora", "predlast+encfirst"])
def test_pretrained_weights_bit_identical_after_adapted_episodes(setup, preset):
    _, ds, model = setup
    ref = state(model)
    factory = make_adapter_factory(AdaptConfig(preset=preset, **FAST))
    events = list(iterate_evaluation(model, problems(ds, 4), SMALL, batch=2, adapter_factory=factory))
    recs = [r.steps[-1].adapt for ev in events for r in ev.episodes]
    assert recs and all(r["param_change"] > 0 for r in recs)  # the episodes really adapted
    assert same_state(model, ref) and not model.training


@pytest.mark.parametrize("norm_mode", ["eval", "train"])
def test_stop_gradient(setup, norm_mode):
    _, _, model = setup
    tr = transitions(1, shift="dark")
    proj = [n for n, _ in model.named_parameters() if n.startswith("encoder.proj.")]

    def update(stop_grad):  # SGD at lr 1: the weight change is minus the gradient
        ad = Adapter(model, 1, AdaptConfig(preset="predlast+enclast", optimizer="sgd", pred_lr=1.0, enc_lr=1.0,
                                           buffer="none", stop_grad=stop_grad, norm_mode=norm_mode))
        ad.observe([0], tr)
        base = dict(model.named_parameters())
        return {n: base[n].detach() - ad.episode_parameters(0)[n] for n in proj}

    def manual(detach):  # train norm: the encoder's BatchNorm on the buffer's batch statistics, as PyTorch's
        m = copy.deepcopy(model)
        m.encoder.train(norm_mode == "train")
        pix = torch.from_numpy(np.stack(tr[0]["pixels"]))[None]
        z = m.encode(pix, torch.from_numpy(np.stack(tr[0]["proprio"]))[None])
        target = z[:, 1:].detach() if detach else z[:, 1:]
        loss = F.mse_loss(m.predict(z[:, :1], tr[0]["action"][None, None]), target)
        return dict(zip(proj, torch.autograd.grad(loss, [dict(m.named_parameters())[n] for n in proj])))

    sg, no_sg = update(True), update(False)
    g_sg, g_full = manual(True), manual(False)
    for n in proj:  # two float32 computation orders of one gradient: agree to 1e-4 of its largest element
        for got, ref in ((sg[n], g_sg[n]), (no_sg[n], g_full[n])):
            torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4 * ref.abs().max().item())
    assert any((sg[n] - no_sg[n]).abs().max() > 1e-6 for n in proj)


def test_one_step_lowers_the_loss_on_a_shifted_transition(setup):
    _, _, model = setup
    for buffer in ("none", "recent5"):
        ad = Adapter(model, 1, AdaptConfig(buffer=buffer, pred_lr=1e-4, enc_lr=1e-4))
        recs = [ad.observe([0], [t])[0] for t in transitions(3, shift="dark")]
        for r in recs:
            assert r["updated"] and r["loss_after"] < r["loss_before"]


def test_recent_and_none_buffers_keep_their_segments(setup):
    _, _, model = setup
    trs = transitions(6)
    feats = lambda ad, ts: ad.features(np.stack([ts[0]["pixels"][0]] + [t["pixels"][1] for t in ts]))  # noqa: E731
    ad = Adapter(model, 1, AdaptConfig(buffer="recent3", steps=0, norm_mode="eval"))  # eval: buffers hold features
    for k, t in enumerate(trs):
        ad.observe([0], [t])
        x, p, a = ad.buffers[0].segments()
        kept = trs[max(0, k - 2): k + 1]  # the last 3 transitions, merged into one 4-frame sequence
        assert x.shape[:2] == (1, len(kept) + 1) and torch.equal(x[0], feats(ad, kept))
        assert torch.equal(a[0], torch.stack([t["action"] for t in kept]))
        assert np.allclose(p[0, -1].numpy(), kept[-1]["proprio"][1])
    ad = Adapter(model, 1, AdaptConfig(buffer="none", norm_mode="eval"))
    for t in trs[:3]:
        rec = ad.observe([0], [t])[0]
        x, _, a = ad.buffers[0].segments()
        assert rec["buffer"] == 1 and x.shape[:2] == (1, 2) and torch.equal(a[0, 0], t["action"])
        assert rec["new_loss_before"] == pytest.approx(rec["loss_before"])


def test_hard_buffer_keeps_the_highest_loss_segments_and_the_newest(setup):
    _, _, model = setup
    ad = Adapter(model, 1, AdaptConfig(buffer="hard3", norm_mode="eval", **FAST))  # eval: buffers hold features
    for k, t in enumerate(transitions(7)):
        before = [(s["a"], s["score"]) for s in ad.buffers[0]]
        ad.observe([0], [t])
        kept = [s["a"] for s in ad.buffers[0]]
        assert len(kept) == min(k + 1, 3) and torch.equal(kept[-1], t["action"])  # the newest is always kept
        top = sorted(before, key=lambda b: -b[1])[:2] if len(before) >= 3 else before
        assert sorted(map(id, kept[:-1])) == sorted(id(a) for a, _ in top)
    # scores are the segment losses after the update (re-scored with the adapted weights)
    m = copy.deepcopy(model)
    m.load_state_dict(ad.episode_parameters(0), strict=False)
    x, p, a = ad.buffers[0].segments()
    for i, s in enumerate(ad.buffers[0]):
        z = torch.cat([m.encoder.proj(x[i]), m.encode_proprio(p[i])], -1)
        assert s["score"] == pytest.approx(m.sequence_loss(z[None], a[i][None]).item(), rel=1e-4)


def test_fresh_lora_reproduces_the_base_model(setup):
    _, _, model = setup
    ad = Adapter(model, 2, AdaptConfig(preset="lora"))
    base = dict(model.named_parameters())
    assert all(torch.equal(v, base[k]) for k, v in ad.episode_parameters(1).items())
    trs = transitions(3)
    pix = torch.from_numpy(np.stack([np.stack([t["pixels"][0] for t in trs])] * 2))
    prop = torch.from_numpy(np.stack([np.stack([t["proprio"][0] for t in trs])] * 2))
    view = ad.model_for([0, 1])
    with torch.no_grad():
        z = view.encode(pix, prop)
        z_ref = model.encode(pix, prop)  # functional (per-episode) vs module weights: float32 rounding only
        torch.testing.assert_close(z, z_ref, rtol=1e-5, atol=1e-5 * z_ref.abs().max().item())
        a_hist, acts = torch.randn(2, 2, 10), torch.randn(2 * 4, 5, 10)
        r_ref = model.rollout(z, a_hist, acts)
        torch.testing.assert_close(view.rollout(z, a_hist, acts), r_ref, rtol=1e-5, atol=1e-5 * r_ref.abs().max().item())


@pytest.mark.parametrize("planner,preset", [("cem", "predlast+enclast"), ("gd", "predlast+enclast"), ("cem", "lora")])
def test_batched_adaptation_matches_one_by_one(setup, planner, preset):
    _, ds, model = setup
    cfg = replace(SMALL, planner=planner)
    acfg = AdaptConfig(preset=preset, **FAST)
    ad = Adapter(model, 3, acfg)
    batched = collect_records(model, problems(ds), cfg, ad)
    assert ad.fallback is None  # the vmapped path ran
    single = [collect_records(model, [p], cfg, Adapter(model, 1, acfg))[0] for p in problems(ds)]
    looped = collect_records(model, problems(ds), cfg, Adapter(model, 3, replace(acfg, batched=False)))
    for rb, rs, rl in zip(batched, single, looped):
        for other in (rs, rl):
            assert rb.mpc_steps == other.mpc_steps
            np.testing.assert_allclose([s.state for s in rb.steps], [s.state for s in other.steps], atol=1e-3)
            for key in ("loss_before", "loss_after", "new_loss_before", "param_change"):
                np.testing.assert_allclose([s.adapt[key] for s in rb.steps], [s.adapt[key] for s in other.steps],
                                           rtol=1e-3, atol=1e-6)


def test_invalid_knobs_raise_clear_errors(setup):
    _, _, model = setup
    with pytest.raises(ValueError, match="valid presets: frozen, predlast\\+enclast"):
        make_adapter_factory(AdaptConfig(preset="predall"))
    for bad in (dict(pred_lr=0.0), dict(enc_lr=-1e-5), dict(pred_lr=math.nan), dict(lr_scale=math.inf)):
        with pytest.raises(ValueError, match=r"finite number in \(0, "):
            AdaptConfig(**bad).validate()
    for bad, what in ((dict(buffer="recent0"), "buffer_size"), (dict(buffer_size=0), "buffer_size"),
                      (dict(steps=-1), "steps"), (dict(every=0), "every")):
        with pytest.raises(ValueError, match=what):
            AdaptConfig(**bad).validate()
    with pytest.raises(ValueError, match="valid buffers"):
        AdaptConfig(buffer="fifo").validate()
    with pytest.raises(ValueError, match="valid optimizers"):
        AdaptConfig(optimizer="lbfgs").validate()
    with pytest.raises(ValueError, match="needs parameter-name patterns"):
        AdaptConfig(preset="custom").validate()
    with pytest.raises(ValueError, match="matches no parameter"):
        Adapter(model, 1, AdaptConfig(preset="custom", custom=("decoder.*",)))
    c = AdaptConfig(buffer="hard3")
    assert (c.buffer, c.buffer_size, c.to_dict()["buffer"]) == ("hard", 3, "hard3")
    assert set(PRESETS) >= {"frozen", "predlast+enclast", "predfirst+enclast", "predfirstlast+enclast",
                            "predlast+encfirst", "predlast+encfrozen", "lora"}


def test_non_finite_loss_skips_the_update_without_touching_weights(setup):
    _, _, model = setup
    good, bad = transitions(1)[0], dict(transitions(1)[0])
    bad["proprio"] = (bad["proprio"][0], np.full(4, np.nan, np.float32))
    ad = Adapter(model, 2, AdaptConfig(buffer="none", **FAST))
    r_bad, r_good = ad.observe([0, 1], [bad, good])
    assert r_bad["skipped"] and r_bad["skips"] == 1 and not r_bad["updated"] and r_bad["param_change"] == 0
    assert not changed(ad, model, 0) and all(torch.isfinite(v).all() for v in ad.params.values())
    assert not r_good["skipped"] and r_good["updated"] and changed(ad, model, 1)  # the other episode adapted
    r_bad2 = ad.observe([0, 1], [good, good])[0]  # "none" buffer: the bad segment is gone, adaptation resumes
    assert r_bad2["updated"] and r_bad2["skips"] == 1


def test_batchnorm_running_stats_unchanged_and_eval_mode_used(setup):
    _, _, model = setup
    ref = state(model)
    model.train()  # even a model left in train mode is adapted in eval mode (flags restored afterwards)
    try:
        ad = Adapter(model, 1, AdaptConfig(preset="predlast+encfirst", **FAST))
        trs = transitions(4)
        for t in trs:
            rec = ad.observe([0], [t])[0]
        assert rec["param_change"] > 0 and model.training
        assert any(k.startswith("encoder.rb1.norm") for k in changed(ad, model))  # BN affine params adapt ...
    finally:
        model.eval()
    assert same_state(model, ref)  # ... but running mean/var (and all base weights) are untouched
    m = copy.deepcopy(model)
    m.load_state_dict(ad.episode_parameters(0), strict=False)
    pix = torch.from_numpy(np.stack([t["pixels"][1] for t in trs]))[None]
    prop = torch.from_numpy(np.stack([t["proprio"][1] for t in trs]))[None]
    with torch.no_grad():  # planning encode = the eval-mode model with this episode's weights
        torch.testing.assert_close(ad.model_for([0]).encode(pix, prop), m.encode(pix, prop), rtol=1e-5, atol=1e-5)


def test_adapt_every_k_and_zero_steps(setup):
    _, _, model = setup
    ad = Adapter(model, 1, AdaptConfig(every=2, **FAST))
    assert [ad.observe([0], [t])[0]["updated"] for t in transitions(4)] == [False, True, False, True]
    ad = Adapter(model, 1, AdaptConfig(steps=0))
    assert not any(ad.observe([0], [t])[0]["updated"] for t in transitions(2)) and not changed(ad, model)


def test_surprise_gate_updates_only_surprised_episodes(setup):
    _, _, model = setup
    clean, dark = transitions(1)[0], transitions(1, shift="dark")[0]
    probe = Adapter(model, 2, AdaptConfig(buffer="none", steps=0)).observe([0, 1], [clean, dark])
    lo, hi = sorted(r["new_loss_before"] for r in probe)
    assert lo < hi
    ad = Adapter(model, 2, AdaptConfig(buffer="none", **{**FAST, "gate": (lo + hi) / 2}))
    recs = ad.observe([0, 1], [clean, dark] if probe[0]["new_loss_before"] == lo else [dark, clean])
    quiet, surprised = recs
    assert quiet["gated"] and not quiet["updated"] and not changed(ad, model, 0) and quiet["param_change"] == 0
    assert not surprised["gated"] and surprised["updated"] and changed(ad, model, 1)
    assert quiet["loss_after"] == quiet["loss_before"] and not quiet["skipped"]  # gating is not a skip
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"gate must be a finite number in \[0, 1000\]"):
            AdaptConfig(gate=bad).validate()
    with pytest.raises(ValueError, match="valid choices: buffer, newest"):
        AdaptConfig(gate_on="max").validate()


def test_gate_looks_at_the_buffer_loss_or_the_newest_loss(setup):
    _, _, model = setup
    stream = transitions(5)
    probe = Adapter(model, 1, AdaptConfig(buffer="recent5", steps=0))
    last = [probe.observe([0], [t])[0] for t in stream][-1]
    buffer_loss, newest_loss = last["loss_before"], last["new_loss_before"]
    assert buffer_loss != newest_loss
    gate = (buffer_loss + newest_loss) / 2  # between the two: exactly one signal passes
    for gate_on, signal in (("buffer", buffer_loss), ("newest", newest_loss)):
        ad = Adapter(model, 1, AdaptConfig(buffer="recent5", every=5, gate_on=gate_on, **{**FAST, "gate": gate}))
        rec = [ad.observe([0], [t])[0] for t in stream][-1]  # every=5: only the 5th chunk may update
        assert rec["loss_before"] == buffer_loss and rec["updated"] is (signal > gate), gate_on
        assert rec["gated"] is not rec["updated"]


def test_cli_evaluate_with_adaptation(setup, tmp_path, capsys):
    root, _, model = setup
    from adajepa_mini.checkpoint import save_checkpoint
    from adajepa_mini.cli import main
    from adajepa_mini.result_files import read_result
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, model, dataset={"path": str(root / "data")})
    assert main(["evaluate", "--checkpoint", str(ckpt), "--adapt", "everything", "--quiet"]) == 2
    assert "valid presets" in capsys.readouterr().err
    out = tmp_path / "ev.json"
    assert main(["evaluate", "--checkpoint", str(ckpt), "--episodes", "2", "--seeds", "0", "--max-steps", "2",
                 "--adapt", "predlast+enclast", "--buffer", "hard3", "--adapt-steps", "2", "--lr-scale", "2",
                 "--out", str(out), "--quiet"]) == 0
    r = read_result(out, episodes=True)  # the summary + its episode records (per-step traces are not kept)
    assert r["label"] == "predlast+enclast" and r["adapt_ms_median"] > 0
    assert r["config"]["adapt"] == {**r["config"]["adapt"], "buffer": "hard3", "steps": 2, "lr_scale": 2.0}
    assert [e["index"] for e in r["episodes"]] == [0, 1]


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_lr_decay_shrinks_each_later_update_geometrically(setup, optimizer):
    """Same weights and buffer before the second update, so its step under lr_decay=0.5 is exactly half."""
    _, _, model = setup
    trs = transitions(2)
    deltas = []
    for decay in (1.0, 0.5):
        ad = Adapter(model, 1, AdaptConfig(buffer="recent5", optimizer=optimizer, lr_decay=decay, **FAST))
        ad.observe([0], trs[:1])
        w1 = {k: v.clone() for k, v in ad.episode_parameters(0).items()}
        ad.observe([0], trs[1:])
        deltas.append({k: ad.episode_parameters(0)[k] - w1[k] for k in ad.init})
        if decay == 1.0:
            first = w1
        else:
            assert all(torch.equal(first[k], w1[k]) for k in ad.init)  # the first update is not decayed
    assert any(d.abs().max() > 0 for d in deltas[0].values())
    for k in deltas[0]:
        torch.testing.assert_close(deltas[1][k], 0.5 * deltas[0][k], rtol=1e-4, atol=1e-7)
    for bad in (0.0, 1.5, math.nan, True):
        with pytest.raises(ValueError, match=r"lr_decay must be a finite number in \(0, 1\]"):
            AdaptConfig(lr_decay=bad).validate()


def test_gated_rows_match_whether_masked_or_split_off(setup):
    """2 of 3 surprised: one masked batched step; 1 of 3: a subset step. Either way the surprised episodes
    end exactly where they would alone and the quiet one is untouched."""
    _, _, model = setup
    clean, dark = transitions(1)[0], transitions(1, shift="dark")[0]
    probe = Adapter(model, 2, AdaptConfig(buffer="none", steps=0)).observe([0, 1], [clean, dark])
    gate = (probe[0]["new_loss_before"] + probe[1]["new_loss_before"]) / 2
    quiet_tr, loud_tr = (clean, dark) if probe[0]["new_loss_before"] < gate else (dark, clean)
    cfg = AdaptConfig(buffer="none", **{**FAST, "gate": gate})
    alone = Adapter(model, 1, cfg)
    alone.observe([0], [loud_tr])
    for trs in ([loud_tr, quiet_tr, loud_tr], [quiet_tr, loud_tr, quiet_tr]):
        ad = Adapter(model, 3, cfg)
        recs = ad.observe([0, 1, 2], trs)
        for e, (tr, r) in enumerate(zip(trs, recs)):
            if tr is quiet_tr:
                assert r["gated"] and not changed(ad, model, e) and r["loss_after"] == r["loss_before"]
            else:
                assert r["updated"]
                for k, v in alone.episode_parameters(0).items():
                    torch.testing.assert_close(ad.episode_parameters(e)[k], v, rtol=0, atol=STEP_ATOL)


@pytest.mark.parametrize("planner", ["cem", "gd"])
def test_a_rope_model_adapts_only_its_selected_layers_through_the_cached_rollout(setup, planner):
    from adajepa_mini.model import MODEL_PRESETS, WorldModel
    _, ds, base = setup
    torch.manual_seed(0)
    model = WorldModel(MODEL_PRESETS["tiny_rope"]).eval()
    model.load_state_dict({k: v for k, v in base.state_dict().items() if not k.startswith("predictor.")}, strict=False)
    ref = state(model)
    acfg = AdaptConfig(preset="predlast+enclast", **FAST)
    ad = Adapter(model, 3, acfg)
    batched = collect_records(model, problems(ds), replace(SMALL, planner=planner), ad)
    assert ad.fallback is None and all(s.adapt["param_change"] > 0 for r in batched for s in r.steps)
    assert all(k.startswith(EXPECTED["predlast+enclast"]) for k in changed(ad, model))
    single = [collect_records(model, [p], replace(SMALL, planner=planner), Adapter(model, 1, acfg))[0]
              for p in problems(ds)]
    for rb, rs in zip(batched, single):      # episodes batched through the vmapped cache = one by one
        np.testing.assert_allclose([s.state for s in rb.steps], [s.state for s in rs.steps], atol=1e-3)
    assert same_state(model, ref)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator only")
def test_freed_large_tensors_are_reused_without_page_faults():
    """set_threads (every entry point, this suite's conftest too) keeps freed memory: a second 64 MB tensor, like
    an adaptation step's per-episode gradients, reuses the first one's pages instead of faulting in new ones."""
    assert settings.keep_freed_memory()

    def faults_of_one_allocation() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        x = torch.ones(16 << 20)
        del x
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    counts = [faults_of_one_allocation() for _ in range(6)]   # the first one or two extend the heap
    assert counts[-1] < 1000     # mapped afresh every time (glibc alone, over 32 MB): 16,384 pages of 4 KB


@pytest.mark.parametrize("preset", ["predlast+enclast", "predfirst+enclast", "lora"])
def test_adapted_rope_planning_folds_each_episodes_own_weights(preset):
    """A planner's rollout_from on the adapted model folds the rotations into every episode's own qkv weights
    (the blocks that adapt) or the shared ones once: the same rollouts as the per-call path, which really
    depend on the episode's weights."""
    torch.manual_seed(0)
    model = WorldModel(MODEL_PRESETS["tiny_rope"]).eval()
    ad = Adapter(model, 2, AdaptConfig(preset=preset, optimizer="sgd", pred_lr=0.5, enc_lr=0.5, gate=0.0))
    for t0, t1 in zip(transitions(2), transitions(2, seed=1)):   # each episode its own weights
        ad.observe([0, 1], [t0, t1])
    view = ad.model_for([0, 1])
    z, a_hist = torch.randn(2, 3, model.obs_dim), torch.randn(2, 2, 10)
    roll = view.rollout_from(z, a_hist)
    for rows in (2, FOLD_MIN_ROWS):   # GD-like (adapted blocks rotate each frame), CEM-like (each episode folds)
        acts = torch.randn(2 * rows, 5, 10)
        with torch.no_grad():
            ref = view.rollout(z, a_hist, acts)
            for _ in range(2):                                            # the second call reuses the folded weights
                torch.testing.assert_close(roll(acts), ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())
            assert not torch.allclose(ref, model.rollout(z, a_hist, acts))  # the adapted weights do matter
