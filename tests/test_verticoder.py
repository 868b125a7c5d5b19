"""SWAE, VertiCoder pretext model and the FKD / IKD / BC / PR heads."""

from __future__ import annotations

import pytest
import torch

from vertiplan.geometry import compose_delta
from vertiplan.models.heads import BC, FKD, IKD, PR, build_model
from vertiplan.models.swae import SWAE, SWAEConfig
from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig, token_order

torch.set_num_threads(1)


def small_config(**kw) -> VertiCoderConfig:
    swae = SWAEConfig(latent_dim=32, channels=(8, 8, 16, 16, 16))
    return VertiCoderConfig(d_model=32, n_heads=4, d_ff=64, n_layers=2, swae=swae, **kw)


def batch(b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "patches": torch.rand(b, 20, 40, 40, generator=g) * 2 - 1,
        "deltas": torch.randn(b, 20, 6, generator=g) * 0.02,
        "actions": torch.rand(b, 20, 2, generator=g) * 2 - 1,
        "next_patch": torch.rand(b, 40, 40, generator=g) * 2 - 1,
        "target_delta": torch.randn(b, 6, generator=g) * 0.02,
        "target_action": torch.rand(b, 2, generator=g) * 2 - 1,
        "goal": torch.randn(b, 2, generator=g),
        "poses": torch.randn(b, 20, 6, generator=g),
    }


def test_shapes_and_parameter_counts():
    torch.manual_seed(0)
    swae = SWAE()
    p = torch.rand(3, 5, 40, 40)
    z = swae.encode(p)
    assert z.shape == (3, 5, 128)
    assert swae.decode(z).shape == (3, 5, 40, 40)
    v = VertiCoder(swae=swae).eval()
    b = batch(2)
    ctx = v.encode(b["patches"], b["deltas"], b["actions"])
    assert ctx.shape == (2, 128) and torch.isfinite(ctx).all()
    fkd = FKD(v, frozen=True)
    assert fkd.eval()(b["patches"], b["deltas"], b["actions"], b["poses"][:, -1]).shape == (2, 6)
    assert IKD(v).eval()(b["patches"], b["deltas"], b["actions"], b["target_delta"]).shape == (2, 2)
    assert BC(v).eval()(b["patches"], b["deltas"], b["actions"], b["goal"]).shape == (2, 2)
    assert PR(v).eval()(b["patches"], b["deltas"], b["actions"]).shape == (2, 40, 40)
    # The paper: ~0.01 M learnable parameters frozen (the head), ~0.88 M fine-tuned, 2.71 M total
    # (transformer + SWAE encoder; our SWAE also holds its decoder).
    assert 10_000 < fkd.learnable_parameters() < 12_000
    fine = FKD(v, frozen=False)
    assert 0.8e6 < fine.learnable_parameters() < 0.9e6
    enc = sum(p.numel() for n, p in v.swae.named_parameters() if n.startswith("encoder"))
    assert 2.6e6 < enc + fine.learnable_parameters() < 2.8e6


def test_swae_fused_encoder_matches_eval_encoder():
    torch.manual_seed(1)
    swae = SWAE()
    for m in swae.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # non-trivial running statistics
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    swae.eval()
    p = torch.rand(6, 40, 40) * 2 - 1
    with torch.no_grad():
        assert torch.allclose(swae.fused_encoder()(p), swae.encode(p), atol=1e-5, rtol=1e-4)


def test_swae_loss_trains():
    torch.manual_seed(0)
    swae = SWAE(SWAEConfig(latent_dim=16, channels=(8, 8, 8, 8, 8), n_projections=50))
    b = {"patches": (torch.rand(16, 40, 40) > 0.5).float() * 0.5}
    opt = torch.optim.Adam(swae.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss, info = swae.loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else info["recon"]
    assert set(info) >= {"loss", "recon", "sw"}
    assert info["recon"] < 0.5 * first


@pytest.mark.parametrize("ratio,expected", [(0.75, 45), (0.9, 54), (0.0, 0)])
def test_masking_ratio_is_applied(ratio, expected):
    torch.manual_seed(0)
    v = VertiCoder(small_config(mask_ratio=ratio))
    mask = v.random_mask(64)
    assert mask.shape == (64, 61)
    assert not mask[:, 0].any()  # ctx is never masked
    assert (mask[:, 1:].sum(1) == expected).all()
    if 0 < expected < 60:
        assert mask[:, 1:].float().mean(0).min() > 0  # every position gets masked sometimes
    # masked positions carry exactly the mask vector (+ position), the others their own token
    b = batch(64)
    lat = v.swae.encode(b["patches"])
    x, clean = v.embed(lat, b["deltas"], b["actions"], obs_mask=mask)
    raw = x - v.pos_embed
    assert torch.allclose(raw[mask], v.mask_token.expand(int(mask.sum()), -1), atol=1e-6)
    assert torch.allclose(raw[~mask], clean[~mask], atol=1e-6)
    _, info = v.loss(b)
    assert info["masked_fraction"] == pytest.approx(expected / 60)


@pytest.mark.parametrize("ordering", ["sequential", "interleaved"])
def test_ordering_gives_documented_token_order(ordering):
    order = token_order(ordering)
    assert order[0] == ("ctx", -1) and len(order) == 61
    if ordering == "sequential":
        assert order[1:21] == [("patch", k) for k in range(20)]
        assert order[21:41] == [("action", k) for k in range(20)]
        assert order[41:61] == [("pose", k) for k in range(20)]
    else:
        for k in range(20):
            assert order[1 + 3 * k : 4 + 3 * k] == [("patch", k), ("action", k), ("pose", k)]
    torch.manual_seed(0)
    v = VertiCoder(small_config(ordering=ordering))
    b = batch(2)
    lat = v.swae.encode(b["patches"])
    _, clean = v.embed(lat, b["deltas"], b["actions"])
    nd = v.normalise_deltas(b["deltas"])
    for pos, (kind, k) in enumerate(order[1:], start=1):
        want = {"patch": lat[:, k], "action": v.action_tok(b["actions"][:, k]), "pose": v.pose_tok(nd[:, k])}
        assert torch.allclose(clean[:, pos], want[kind], atol=1e-6), (pos, kind, k)


def test_bad_config_and_inputs_rejected():
    with pytest.raises(ValueError, match="ordering"):
        VertiCoderConfig(ordering="random")
    with pytest.raises(ValueError, match="mask_ratio"):
        VertiCoderConfig(mask_ratio=1.0)
    v = VertiCoder(small_config()).eval()
    b = batch(2)
    with pytest.raises(ValueError, match="deltas"):
        v.encode(b["patches"], b["deltas"][:, :10], b["actions"])
    with pytest.raises(ValueError, match="actions"):
        v.encode(b["patches"], b["deltas"], b["actions"][..., :1])
    with pytest.raises(ValueError, match="patches"):
        v.encode(b["patches"][:, :, :20], b["deltas"], b["actions"])
    with pytest.raises(ValueError, match="next_patch"):
        v.loss({k: b[k] for k in ("patches", "deltas", "actions")})
    with pytest.raises(ValueError, match="delta_scale"):
        VertiCoder(small_config(), stats={"delta_scale": [1.0, 2.0]})


def test_window_conventions():
    """The oldest delta is ignored; IKD/BC do not see a_t, FKD does."""
    torch.manual_seed(0)
    v = VertiCoder(small_config()).eval()
    b = batch(3)
    changed_first = b["deltas"].clone()
    changed_first[:, 0] += 1.0
    changed_at = b["actions"].clone()
    changed_at[:, -1] = -changed_at[:, -1]
    with torch.no_grad():
        c0 = v.encode(b["patches"], b["deltas"], b["actions"])
        assert torch.equal(c0, v.encode(b["patches"], changed_first, b["actions"]))
        fkd, ikd, bc = FKD(v).eval(), IKD(v).eval(), BC(v).eval()
        f0 = fkd(b["patches"], b["deltas"], b["actions"], b["poses"][:, -1])
        f1 = fkd(b["patches"], b["deltas"], changed_at, b["poses"][:, -1])
        assert (f0 - f1).abs().max() > 1e-6
        i0 = ikd(b["patches"], b["deltas"], b["actions"], b["target_delta"])
        assert torch.equal(i0, ikd(b["patches"], b["deltas"], changed_at, b["target_delta"]))
        g0 = bc(b["patches"], b["deltas"], b["actions"], b["goal"])
        assert torch.equal(g0, bc(b["patches"], b["deltas"], changed_at, b["goal"]))
        # FKD output = the head's physical delta composed onto the current pose
        d = fkd.predict_delta(b["patches"], b["deltas"], b["actions"])
        assert torch.allclose(f0, compose_delta(b["poses"][:, -1], d), atol=1e-6)


@pytest.mark.parametrize("cls", [FKD, IKD, BC, PR])
def test_frozen_means_frozen_and_finetuning_changes_backbone(cls):
    torch.manual_seed(0)
    v = VertiCoder(small_config(), stats={"delta_scale": [0.05, 0.01, 0.01, 0.02, 0.02, 0.05]})
    b = batch(4)
    for frozen in (True, False):
        model = cls(v, frozen=frozen)
        model.train()
        assert model.head.training
        assert model.backbone.training is (not frozen)
        assert not model.backbone.swae.training  # the SWAE is always frozen
        before = {k: t.clone() for k, t in model.backbone.state_dict().items()}
        opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
        loss, info = model.loss(b)
        assert torch.isfinite(loss) and info["loss"] == pytest.approx(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        grads = [p.grad for n, p in model.backbone.named_parameters() if not n.startswith("swae.")]
        if frozen:
            assert all(not p.requires_grad for p in model.backbone.parameters())
            assert all(g is None for g in grads)
        else:
            assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.head.parameters())
        opt.step()
        after = model.backbone.state_dict()
        changed = [k for k in before if not torch.equal(before[k], after[k])]
        if frozen:
            assert changed == []
        else:
            assert any(k.startswith("encoder.") for k in changed)
            assert not any(k.startswith("swae.") for k in changed)


def test_pretext_loss_decreases():
    torch.manual_seed(0)
    v = VertiCoder(small_config(dropout=0.0))
    b = batch(8)
    opt = torch.optim.AdamW([p for p in v.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(30):
        loss, info = v.loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(info["next_patch"])
    assert losses[-1] < 0.5 * losses[0]


def test_build_model_from_arch_round_trip():
    v = VertiCoder(small_config(ordering="interleaved", mask_ratio=0.9))
    for cls in (FKD, IKD, BC, PR):
        m = cls(v, frozen=False)
        m2 = build_model(m.arch(), m.stats())
        assert type(m2) is cls and m2.arch() == m.arch()
        assert {k: t.shape for k, t in m2.state_dict().items()} == {
            k: t.shape for k, t in m.state_dict().items()
        }
    assert build_model(v.arch()).config == v.config
    with pytest.raises(ValueError, match="unknown model kind"):
        build_model({"kind": "xyz", "backbone": v.config.to_dict()})


def test_conv_as_dense_equals_the_conv_it_replaces() -> None:
    """The dense matrix of the encoder's last conv, built tap by tap, is exactly the conv: its product
    with a flattened channels-last input equals F.conv2d on that input (float64), for odd and even
    input sizes."""
    import torch.nn.functional as F

    from vertiplan.models.verticoder_kernels import conv_as_dense

    g = torch.Generator().manual_seed(0)
    for h, w in ((3, 3), (4, 5)):
        wt = torch.randn(6, 4, 3, 3, generator=g, dtype=torch.float64)
        x = torch.randn(2, 4, h, w, generator=g, dtype=torch.float64)
        ref = F.conv2d(x, wt, None, 2, 1)  # (2, 6, Ho, Wo)
        m = conv_as_dense(wt, (h, w), 2, 1)
        got = x.permute(0, 2, 3, 1).reshape(2, -1) @ m.t()  # rows (h, w, c) in, (ho, wo, c) out
        want = ref.permute(0, 2, 3, 1).reshape(2, -1)
        assert m.shape == (want.shape[1], 4 * h * w)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
