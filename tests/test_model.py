"""Tests for adajepa_mini.model: shapes, causality, rollout, losses, stop-gradient, decoder."""
from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from adajepa_mini.model import Decoder, ModelConfig, WorldModel, count_parameters, parameter_groups, to_uint8_image
from adajepa_mini.objectives import curvature, latent_std, variance_hinge

TINY = ModelConfig(channels=(8, 8, 16, 16, 16), proj_hidden=32, visual_dim=16, proprio_emb=8,
                   action_emb=8, depth=2, heads=2)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def assert_same_up_to_rounding(got: torch.Tensor, ref: torch.Tensor) -> None:
    """One value computed two ways (other batch shapes or kernels): float32 rounding, relative to its scale."""
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5 * ref.abs().max().item())


def make(cfg: ModelConfig = TINY, seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(cfg).eval()


def rand_z(model: WorldModel, *shape: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(*shape, model.obs_dim, generator=torch.Generator().manual_seed(seed))


def rand_a(*shape: int, seed: int = 2) -> torch.Tensor:
    return torch.randn(*shape, 10, generator=torch.Generator().manual_seed(seed))


def test_config_dims_and_json_roundtrip():
    cfg = ModelConfig()
    assert (cfg.token_dim, cfg.obs_dim) == (128, 112)
    d = json.loads(json.dumps(TINY.to_dict()))
    assert ModelConfig.from_dict(d) == TINY
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({**d, "bogus": 1})


def test_default_model_encodes_to_visual_dim():
    model = make(ModelConfig())
    z = model.encode(torch.zeros(2, 64, 64, 3, dtype=torch.uint8), torch.zeros(2, 4))
    assert z.shape == (2, 112) and model.visual_dim == 96 and model.obs_dim == 112
    for i in range(1, 6):  # the adaptation presets address these by name
        assert hasattr(model.encoder, f"rb{i}")
    assert isinstance(model.encoder.proj[-1], torch.nn.LayerNorm)


def test_encode_uint8_hwc_equals_float_chw_and_leading_dims():
    model = make()
    pix = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    prop = torch.randn(2, 3, 4)
    z_u8 = model.encode(pix, prop)
    fl = pix.permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0
    z_fl = model.encode(fl, prop)
    assert z_u8.shape == (2, 3, model.obs_dim)
    torch.testing.assert_close(z_u8, z_fl, rtol=1e-5, atol=1e-5)
    # leading dims are just flattened: same as encoding the 6 frames as one batch
    torch.testing.assert_close(z_u8.reshape(6, -1), model.encode(pix.reshape(6, 64, 64, 3), prop.reshape(6, 4)))
    assert model.encode_visual(pix).shape == (2, 3, model.visual_dim)
    torch.testing.assert_close(model.encode(pix.numpy(), prop.numpy()), z_u8)   # numpy, as envs return
    feats = model.trunk_features(pix)                       # cacheable for head-only adaptation
    assert feats.shape == (2, 3, model.encoder.feature_dim)
    torch.testing.assert_close(model.encoder.proj(feats), z_u8[..., :model.visual_dim])


def test_eval_mode_encoding_is_batch_independent():
    model = make()
    pix = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8)
    together = model.encode_visual(pix)
    alone = torch.cat([model.encode_visual(pix[i:i + 1]) for i in range(5)])
    torch.testing.assert_close(together, alone, rtol=1e-4, atol=1e-5)


def test_proprio_normalisation_uses_buffers():
    model = make()
    mean, std = torch.tensor([100.0, 200.0, 0.0, 0.0]), torch.tensor([50.0, 50.0, 75.0, 75.0])
    model.set_normalization(mean, std, torch.zeros(10), torch.ones(10))
    p = torch.randn(3, 4)
    raw = p * std + mean
    torch.testing.assert_close(model.encode_proprio(raw), model.proprio_encoder(p))
    assert "proprio_mean" in model.state_dict() and "action_std" in model.state_dict()


def test_action_normalise_roundtrip():
    model = make()
    am, ast = torch.linspace(-0.1, 0.1, 10), torch.linspace(0.1, 0.3, 10)
    model.set_normalization([0.0] * 4, [1.0] * 4, am, ast)
    a = torch.randn(7, 5, 10)
    torch.testing.assert_close(model.denormalize_actions(model.normalize_actions(a)), a)
    torch.testing.assert_close(model.normalize_actions(am.expand(3, 10)), torch.zeros(3, 10))


def test_predict_shape_and_frame_causal_mask():
    model = make()
    z, a = rand_z(model, 4, 3), rand_a(4, 3)
    out = model.predict(z, a)
    assert out.shape == (4, 3, model.obs_dim)
    z2, a2 = z.clone(), a.clone()
    z2[:, 2] += 1.0
    a2[:, 2] -= 1.0
    out2 = model.predict(z2, a2)
    assert torch.equal(out[:, :2], out2[:, :2])          # the future does not leak backwards
    assert not torch.allclose(out[:, 2], out2[:, 2])      # ... but does change its own position
    a3 = a.clone()
    a3[:, 1] += 1.0
    out3 = model.predict(z, a3)
    assert torch.equal(out[:, 0], out3[:, 0]) and not torch.allclose(out[:, 1], out3[:, 1])
    assert_same_up_to_rounding(model.predict(z, a, last_only=True), out[:, -1:])
    # positions count from the window start: a short window predicts like the prefix of a full one,
    # so the rollout's h < history windows see what training's 3-frame windows taught
    for t in (1, 2):
        assert_same_up_to_rounding(model.predict(z[:, :t], a[:, :t]), out[:, :t])
    with pytest.raises(ValueError):
        model.predict(rand_z(model, 1, 4), rand_a(1, 4))


def manual_rollout(model: WorldModel, z_hist, a_hist, actions):
    """Reference rollout: one predict call per step on explicit per-row windows."""
    hist = model.cfg.history
    zs = list(z_hist.unbind(1))
    acts = list(a_hist.unbind(1))
    out = [zs[-1]]
    for k in range(actions.shape[1]):
        acts.append(actions[:, k])
        zw, aw = torch.stack(zs[-hist:], 1), torch.stack(acts[-hist:], 1)
        nxt = model.predict(zw, aw)[:, -1]
        zs.append(nxt)
        out.append(nxt)
    return torch.stack(out, 1)


@pytest.mark.parametrize("h", [1, 2, 3])
def test_rollout_broadcast_and_matches_manual(h):
    model = make()
    B, H = 6, 5
    z_hist, a_hist, actions = rand_z(model, 1, h), rand_a(1, h - 1), rand_a(B, H, seed=3)
    out = model.rollout(z_hist, a_hist, actions)
    assert out.shape == (B, H + 1, model.obs_dim)
    assert torch.equal(out[:, 0], z_hist[:, -1].expand(B, -1))
    ref = manual_rollout(model, z_hist.expand(B, -1, -1), a_hist.expand(B, -1, -1), actions)
    assert_same_up_to_rounding(out, ref)
    # a batch-1 history broadcast equals an explicitly repeated one; rows differ with their actions
    torch.testing.assert_close(out, model.rollout(z_hist.repeat(B, 1, 1), a_hist.repeat(B, 1, 1), actions))
    assert not torch.allclose(out[0, 1:], out[1, 1:])
    if h == 1:
        torch.testing.assert_close(out, model.rollout(z_hist, None, actions))


def test_rollout_episode_major_stacking():
    model = make()
    E, N, H = 2, 3, 4
    z_hist, a_hist, actions = rand_z(model, E, 2), rand_a(E, 1), rand_a(E * N, H, seed=5)
    out = model.rollout(z_hist, a_hist, actions)
    for e in range(E):
        rows = slice(e * N, (e + 1) * N)
        torch.testing.assert_close(out[rows], model.rollout(z_hist[e:e + 1], a_hist[e:e + 1], actions[rows]))
    with pytest.raises(ValueError):
        model.rollout(rand_z(model, 4, 2), rand_a(4, 1), rand_a(6, H))


def test_rollout_gradient_wrt_actions_finite_and_nonzero():
    model = make()
    actions = torch.zeros(8, 5, 10, requires_grad=True)
    out = model.rollout(rand_z(model, 1, 3), rand_a(1, 2), actions)
    loss = (out[:, -1] - rand_z(model, 1, seed=9)).pow(2).mean()
    loss.backward()
    g = actions.grad
    assert torch.isfinite(g).all()
    assert (g.abs().sum(dim=(0, 2)) > 0).all()  # every planned step influences the final latent


def test_sequence_loss_matches_manual_windows():
    model = make()
    z, a = rand_z(model, 3, 4), rand_a(3, 3)
    torch.testing.assert_close(model.sequence_loss(z, a), F.mse_loss(model.predict(z[:, :3], a), z[:, 1:]))
    z6, a6 = rand_z(model, 2, 6), rand_a(2, 5)   # an adaptation buffer: 3 windows of 3 frames
    ref = torch.stack([F.mse_loss(model.predict(z6[:, s:s + 3], a6[:, s:s + 3]), z6[:, s + 1:s + 4])
                       for s in range(3)]).mean()
    torch.testing.assert_close(model.sequence_loss(z6, a6), ref)
    z2, a2 = rand_z(model, 2, 2), rand_a(2, 1)    # one segment: h = 1
    torch.testing.assert_close(model.sequence_loss(z2, a2), F.mse_loss(model.predict(z2[:, :1], a2), z2[:, 1:]))
    with pytest.raises(ValueError):
        model.sequence_loss(z, rand_a(3, 2))


def test_sequence_loss_stop_gradient():
    model = make()
    z0, a = rand_z(model, 3, 4), rand_a(3, 3)

    def grad_of(fn):
        z = z0.clone().requires_grad_(True)
        fn(z).backward()
        return z.grad

    g_sg = grad_of(lambda z: model.sequence_loss(z, a, stop_grad=True))
    g_manual = grad_of(lambda z: F.mse_loss(model.predict(z[:, :3], a), z[:, 1:].detach()))
    g_full = grad_of(lambda z: model.sequence_loss(z, a, stop_grad=False))
    torch.testing.assert_close(g_sg, g_manual)
    assert torch.equal(g_sg[:, 3], torch.zeros_like(g_sg[:, 3]))   # the last frame is only a target
    assert g_full[:, 3].abs().sum() > 0
    assert not torch.allclose(g_sg, g_full)


def test_curvature_straight_bent_and_masked():
    torch.manual_seed(0)
    p0, d = torch.randn(16), torch.randn(16)
    s = torch.tensor([0.0, 0.5, 2.0, 2.1, 5.0, 9.0])          # collinear, uneven spacing
    line = (p0 + s[:, None] * d)[None]
    assert curvature(line).abs() < 1e-6
    zig = torch.stack([p0, p0 + d, p0 + 2 * d + torch.randn(16), p0 + d])[None]
    assert curvature(zig) > 0.1
    back = torch.stack([p0, p0 + d, p0])[None]                 # reversal: 1 - cos = 2
    torch.testing.assert_close(curvature(back), torch.tensor(2.0))
    stall = torch.stack([p0, p0, p0 + d, p0 + 3 * d])[None].requires_grad_(True)  # zero step masked
    c = curvature(stall)
    assert c.abs() < 1e-6
    c.backward()
    assert torch.isfinite(stall.grad).all()
    assert curvature(p0.expand(2, 5, 16)) == 0.0               # nothing valid -> 0
    assert curvature(line[:, :2]) == 0.0                       # fewer than 3 frames -> 0


def test_variance_hinge_and_latent_std():
    torch.manual_seed(0)
    spread = torch.randn(4096, 32)
    assert variance_hinge(spread) < 0.05
    assert variance_hinge(3.0 * spread) == 0.0
    assert abs(variance_hinge(0.5 * spread).item() - 0.5) < 0.02     # relu(1 - std), std = 0.5
    collapsed = torch.ones(256, 32) + 1e-5 * torch.randn(256, 32)
    assert variance_hinge(collapsed) > 0.95
    std = latent_std(torch.randn(64, 10, 32) * 2.0)
    assert std.shape == (32,) and ((std - 2.0).abs() < 0.25).all()


def test_decoder_shape_range_and_uint8():
    dec = Decoder(TINY)
    torch.manual_seed(0)
    img = dec(torch.randn(2, 3, TINY.visual_dim) * 10)
    assert img.shape == (2, 3, 3, 64, 64)
    assert img.min() >= -1.0 and img.max() <= 1.0
    u8 = to_uint8_image(img)
    assert u8.shape == (2, 3, 64, 64, 3) and u8.dtype == torch.uint8
    assert torch.equal(to_uint8_image(torch.tensor([-1.0, 0.0, 1.0]).view(3, 1, 1)).flatten(),
                       torch.tensor([0, 128, 255], dtype=torch.uint8))


def test_parameter_groups_partition_and_counts():
    model = make()
    groups = parameter_groups(model)
    assert set(groups) == {"encoder", "predictor", "action_proprio"}
    ids = [id(p) for ps in groups.values() for p in ps]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    assert count_parameters(model) == sum(count_parameters(m) for m in
                                          (model.encoder, model.predictor, model.proprio_encoder,
                                           model.action_encoder))
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    assert count_parameters(model, trainable_only=True) == count_parameters(model) - count_parameters(model.encoder)


def test_deterministic_given_seed_and_training_step_runs():
    m1, m2 = make(seed=3).train(), make(seed=3).train()
    for (k, v1), v2 in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.equal(v1, v2), k
    pix = torch.randint(0, 256, (4, 4, 64, 64, 3), dtype=torch.uint8)
    prop, a = torch.randn(4, 4, 4), rand_a(4, 3)
    losses = []
    for m in (m1, m2):
        z = m.encode(pix, prop)
        loss = m.sequence_loss(z, a) + 0.1 * curvature(z[..., :16]) + variance_hinge(z[..., :16])
        loss.backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters())
        losses.append(loss.item())
    assert losses[0] == losses[1]


@pytest.mark.parametrize("kw", [dict(norm="group"), dict(pool="avg"), dict(strides=(2, 2, 2, 1, 1)),
                                dict(predict_delta=True)])
def test_config_variants(kw):
    cfg = ModelConfig(**{**TINY.to_dict(), **kw})
    model = make(cfg)
    z = model.encode(torch.randint(0, 256, (2, 2, 64, 64, 3), dtype=torch.uint8), torch.randn(2, 2, 4))
    assert z.shape == (2, 2, cfg.obs_dim)
    out = model.predict(z, rand_a(2, 2))
    torch.testing.assert_close(model.predict(z, rand_a(2, 2), last_only=True), out[:, -1:])
    if cfg.predict_delta:
        tokens = torch.cat([z, model.action_encoder(rand_a(2, 2))], -1)
        torch.testing.assert_close(out, z + model.predictor(tokens))
    z.sum().backward()  # trunk backward (incl. the strided shortcut) must not crash


def test_bad_configs_raise():
    with pytest.raises(ValueError):
        WorldModel(ModelConfig(strides=(3, 2, 1, 1, 1)))
    with pytest.raises(ValueError):
        WorldModel(ModelConfig(pool="max"))
    with pytest.raises(ValueError):
        WorldModel(ModelConfig(heads=5))


# --- the rope predictor: sliding-window attention with rotary positions and a cached rollout

ROPE = ModelConfig(**{**TINY.to_dict(), "positions": "rope"})


def sliding_rollout(model: WorldModel, z_hist, a_hist, actions):
    """Reference rope rollout: the whole sequence so far through one predict call per step (no cache)."""
    zs, acts = z_hist, torch.cat([a_hist, actions[:, :1]], 1)
    out = [z_hist[:, -1]]
    for k in range(actions.shape[1]):
        nxt = model.predict(zs, acts)[:, -1]
        out.append(nxt)
        zs, acts = torch.cat([zs, nxt[:, None]], 1), torch.cat([acts, actions[:, k + 1:k + 2]], 1)
    return torch.stack(out, 1)


def test_rope_attention_slides_a_window_of_history_frames_per_block():
    model = make(ROPE)
    z, a = rand_z(model, 2, 7), rand_a(2, 7)
    out = model.predict(z, a)                      # any length: the window slides
    reach = ROPE.depth * (ROPE.history - 1)        # frames back a prediction sees: 2 per block
    for t in range(7):
        z2 = z.clone()
        z2[:, t] += 1.0
        changed = (model.predict(z2, a) - out).abs().amax(dim=(0, 2)) > 0
        assert changed.tolist() == [t <= s <= t + reach for s in range(7)]
    # positions are relative: the same frames later in a sequence predict the same
    shifted = model.predict(torch.cat([rand_z(model, 2, 3, seed=7), z], 1), torch.cat([rand_a(2, 3, seed=8), a], 1))
    assert_same_up_to_rounding(shifted[:, 3 + reach:], out[:, reach:])
    assert_same_up_to_rounding(model.predict(z, a, last_only=True), out[:, -1:])


@pytest.mark.parametrize("h", [1, 2, 3])
def test_rope_cached_rollout_matches_the_uncached_sequence(h):
    model = make(ROPE)
    E, N, H = 2, 3, 5
    z_hist, a_hist, actions = rand_z(model, E, h), rand_a(E, h - 1), rand_a(E * N, H, seed=3)
    out = model.rollout(z_hist, a_hist, actions)       # one history row per episode, episode-major samples
    ref = sliding_rollout(model, z_hist.repeat_interleave(N, 0), a_hist.repeat_interleave(N, 0), actions)
    assert out.shape == (E * N, H + 1, model.obs_dim)
    assert_same_up_to_rounding(out, ref)
    assert not torch.allclose(out[0, 1:], out[1, 1:])
    actions.requires_grad_(True)
    model.rollout(z_hist, a_hist, actions)[:, -1].sum().backward()
    assert (actions.grad.abs().sum(dim=(0, 2)) > 0).all()   # GD plans through the cache


def test_rope_position_weights_fold_the_rotation_into_one_product():
    attn = make(ROPE).predictor.blocks[0].attn
    x = torch.randn(4, 1, ROPE.token_dim)
    w, b = attn.position_weights(6)
    for pos in (0, 3, 5):
        q, k, v = attn._qkv(x, pos)                                  # rotated at pos by the rotary table
        folded = F.linear(x, w[pos], b[pos]).view(4, 1, 3, ROPE.heads, -1)
        for i, ref in enumerate((q, k, v)):
            assert_same_up_to_rounding(folded[:, :, i], ref)
    assert not torch.allclose(w[0], w[3])                              # a position really turns the weights
    with pytest.raises(ValueError, match="rotary table"):
        attn.position_weights(10_000)
    # a planner's many rollouts from one state: the history passes once, each call equals rollout
    model = make(ROPE)
    z_hist, a_hist = rand_z(model, 2, 3), rand_a(2, 2)
    roll, unfolded = model.rollout_from(z_hist, a_hist), model.rollout_from(z_hist, a_hist, fold_positions=False)
    for seed in (1, 2):
        actions = rand_a(6, 4, seed=seed)
        ref = model.rollout(z_hist, a_hist, actions)
        assert_same_up_to_rounding(roll(actions), ref)
        torch.testing.assert_close(unfolded(actions), ref, rtol=0, atol=0)
    with pytest.raises(ValueError, match="multiple"):
        roll(rand_a(5, 4))


def test_rope_sequence_loss_is_one_pass_and_the_config_is_checked():
    model = make(ROPE)
    z6, a6 = rand_z(model, 2, 6), rand_a(2, 5)
    torch.testing.assert_close(model.sequence_loss(z6, a6), F.mse_loss(model.predict(z6[:, :5], a6), z6[:, 1:]))
    assert "predictor.pos_embed" not in model.state_dict() and "predictor.pos_embed" in make().state_dict()
    assert not any("rotary" in k for k in model.state_dict())     # derived from the config, not saved
    with pytest.raises(ValueError, match="positions"):
        WorldModel(ModelConfig(positions="alibi"))
    with pytest.raises(ValueError, match="cache"):
        make().predictor.blocks[0].attn.extend(torch.zeros(1, 1, TINY.token_dim), None)
