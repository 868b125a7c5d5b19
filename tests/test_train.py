"""The generic training loop: schedule, determinism, exact resume after a stop or a kill -9,
checkpoint safety, AMP choice, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from _train_toy import SyntheticWindows, ToyModel

from vertiplan.models import train_steps
from vertiplan.models.train import (
    TrainConfig,
    choose_amp,
    collate,
    fit,
    load_train_state,
    lr_at,
    make_optimizer,
)
from vertiplan.models.train_state import optimizer_from_flat, optimizer_to_flat

torch.set_num_threads(1)


def _cfg(**kw) -> TrainConfig:
    base = dict(epochs=3, batch_size=32, lr=3e-3, seed=0, device="cpu", amp="off", progress=False)
    base.update(kw)
    return TrainConfig(**base)


def _model(seed: int = 0) -> ToyModel:
    torch.manual_seed(seed)
    return ToyModel()


def _weights(m: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), (
            f"{k} differs (max |diff| {(a[k].float() - b[k].float()).abs().max()})"
        )


def test_lr_schedule_warmup_then_cosine():
    cfg = _cfg(lr=1.0, warmup_frac=0.1, min_lr_frac=0.0)
    lrs = [lr_at(s, 100, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1)
    assert lrs[9] == pytest.approx(1.0)
    assert all(b <= a + 1e-12 for a, b in zip(lrs[10:], lrs[11:]))  # monotone decay after warm-up
    assert lrs[55] == pytest.approx(0.5, abs=0.02)  # half way through the cosine
    assert lrs[-1] < 0.01


def test_fit_learns_and_writes_checkpoint_and_log(tmp_path):
    data = SyntheticWindows(256)
    m = _model()
    exported = []
    res = fit(m, data, tmp_path, _cfg(epochs=6), stage="toy", export=lambda mod, stem: exported.append(stem))
    assert res.steps == 6 * (256 // 32)
    assert res.epoch_losses[-1] < 0.5 * res.epoch_losses[0], res.epoch_losses
    # frozen means frozen: the frozen layer was never updated
    torch.manual_seed(0)
    assert torch.equal(m.frozen.weight, ToyModel().frozen.weight)
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert len(lines) == 6 and json.loads(lines[-1])["epoch"] == 6
    assert len(exported) == 6  # one export per epoch
    tensors, meta = load_train_state(tmp_path)
    assert meta["global_step"] == res.steps and meta["final"] is True
    assert any(k.startswith("optim.") for k in tensors)
    # running again on a finished folder is a no-op that reports completion
    again = fit(_model(1), data, tmp_path, _cfg(epochs=6), stage="toy")
    assert again.resumed and again.steps == res.steps


def test_same_seed_same_weights_other_seed_differs(tmp_path):
    data = SyntheticWindows(128)
    a = fit(_model(), data, tmp_path / "a", _cfg(epochs=2), stage="toy").module
    b = fit(_model(), data, tmp_path / "b", _cfg(epochs=2), stage="toy").module
    c = fit(_model(), data, tmp_path / "c", _cfg(epochs=2, seed=1), stage="toy").module
    _assert_same(_weights(a), _weights(b))
    assert not torch.equal(a.net[0].weight, c.net[0].weight)


@pytest.mark.parametrize("stop_at", [5, 8, 13])  # mid-epoch, exactly at an epoch end, mid-epoch later
def test_stop_and_resume_is_bit_exact(tmp_path, stop_at):
    data = SyntheticWindows(256)  # 8 steps per epoch
    cfg = _cfg(epochs=3)
    straight = fit(_model(), data, tmp_path / "straight", cfg, stage="toy")
    first = fit(_model(), data, tmp_path / "resumed", cfg, stage="toy", stop_after=stop_at)
    assert first.steps == stop_at
    # a different initialisation proves the weights come from the checkpoint, not the constructor
    second = fit(_model(seed=99), data, tmp_path / "resumed", cfg, stage="toy")
    assert second.resumed and second.steps == straight.steps == 24
    _assert_same(_weights(straight.module), _weights(second.module))
    assert second.epoch_losses == pytest.approx(straight.epoch_losses, rel=0, abs=0)


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time, torch
    sys.path.insert(0, {tests!r})
    from _train_toy import SyntheticWindows, ToyModel
    from vertiplan.models.train import TrainConfig, fit
    torch.set_num_threads(1)

    class Slow(SyntheticWindows):
        def __getitem__(self, i):
            time.sleep(0.004)  # so the parent can kill us mid-run
            return super().__getitem__(i)

    torch.manual_seed(0)
    cfg = TrainConfig(epochs=3, batch_size=32, lr=3e-3, seed=0, device="cpu", amp="off",
                      progress=False, save_every=1)
    fit(ToyModel(), Slow(256), {out!r}, cfg, stage="toy")
    """
)


def test_kill_minus_9_then_resume_matches_straight_run(tmp_path):
    out = tmp_path / "killed"
    script = _KILL_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE)
    deadline = time.time() + 60
    state = out / "train_state.json"
    while time.time() < deadline:  # wait for a mid-run checkpoint, then kill without warning
        if state.is_file():
            try:
                if json.loads(state.read_text())["global_step"] >= 4:
                    break
            except (json.JSONDecodeError, KeyError):
                pass
        if proc.poll() is not None:
            pytest.fail(f"trainer exited early: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = json.loads(state.read_text())["global_step"]
    assert 4 <= killed_at < 24, killed_at
    cfg = _cfg(epochs=3, save_every=1)
    resumed = fit(_model(seed=5), SyntheticWindows(256), out, cfg, stage="toy")
    assert resumed.resumed
    straight = fit(_model(), SyntheticWindows(256), tmp_path / "straight", cfg, stage="toy")
    _assert_same(_weights(straight.module), _weights(resumed.module))


def test_resume_refuses_changed_config_and_torn_checkpoint(tmp_path):
    data = SyntheticWindows(128)
    fit(_model(), data, tmp_path, _cfg(epochs=2), stage="toy", stop_after=3)
    with pytest.raises(ValueError, match="lr"):
        fit(_model(), data, tmp_path, _cfg(epochs=2, lr=1e-2), stage="toy")
    with pytest.raises(ValueError, match="'toy' training state"):
        fit(_model(), data, tmp_path, _cfg(epochs=2), stage="other")
    # simulate a kill between the two writes: JSON from another step than the tensors
    meta = json.loads((tmp_path / "train_state.json").read_text())
    meta["global_step"] += 1
    (tmp_path / "train_state.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="interrupted"):
        fit(_model(), data, tmp_path, _cfg(epochs=2), stage="toy")


def test_optimizer_state_round_trip_without_pickle():
    m = _model()
    opt = make_optimizer(m, _cfg())
    batch = collate([SyntheticWindows(8)[i] for i in range(8)])
    for _ in range(3):
        opt.zero_grad()
        m.loss(batch)[0].backward()
        opt.step()
    tensors, meta = optimizer_to_flat(opt)
    json.dumps(meta)  # the scalar part is plain JSON
    opt2 = make_optimizer(m, _cfg())
    optimizer_from_flat(opt2, tensors, json.loads(json.dumps(meta)))
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]
    for pid in s1["state"]:
        for k, v in s1["state"][pid].items():
            assert torch.equal(v, s2["state"][pid][k])


def test_amp_auto_leaves_module_and_rng_untouched(monkeypatch):
    m = _model()
    before = _weights(m)
    batch = collate([SyntheticWindows(64)[i] for i in range(64)])
    monkeypatch.setattr(train_steps, "native_bf16", lambda: False)  # emulated bf16: not even timed
    assert choose_amp(m, batch, torch.device("cpu"), "auto", n=2) == ("off", {})
    monkeypatch.setattr(train_steps, "native_bf16", lambda: True)
    rng = torch.get_rng_state()
    choice, timing = choose_amp(m, batch, torch.device("cpu"), "auto", n=2)
    assert choice in ("bf16", "off")
    assert set(timing) == {"off", "bf16"} and all(t > 0 for t in timing.values())
    assert torch.equal(rng, torch.get_rng_state())
    _assert_same(before, _weights(m))
    assert choose_amp(m, batch, torch.device("cpu"), "off") == ("off", {})


def test_bf16_training_runs_and_learns(tmp_path):
    res = fit(_model(), SyntheticWindows(256), tmp_path, _cfg(epochs=4, amp="bf16"), stage="toy")
    assert res.amp == "bf16"
    assert res.epoch_losses[-1] < 0.7 * res.epoch_losses[0]


def test_bad_input_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ValueError, match="amp"):
        TrainConfig(amp="fp8")
    with pytest.raises(ValueError, match="device"):
        TrainConfig(device="tpu")
    with pytest.raises(ValueError, match="fewer than one batch"):
        fit(_model(), SyntheticWindows(16), tmp_path / "a", _cfg(), stage="toy")
    frozen = _model().requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        fit(frozen, SyntheticWindows(64), tmp_path / "b", _cfg(), stage="toy")
    with pytest.raises(ValueError, match="loss"):
        fit(torch.nn.Linear(2, 2), SyntheticWindows(64), tmp_path / "c", _cfg(), stage="toy")


# ----------------------------------------------------------------------------------------------
# stages: the speed-ups must not change the losses


def _tiny_vc_stack(tmp_path):
    """A tiny trained-for-a-few-steps SWAE -> VertiCoder on synthetic windows (+ the window cache)."""
    from _train_toy import SyntheticFullWindows

    from vertiplan.data.cache import build_window_cache
    from vertiplan.models.registry import TrainOptions
    from vertiplan.models.stages import train_stage

    data = SyntheticFullWindows(64)
    cache = build_window_cache(data, progress=False)
    stats = {"delta_scale": [0.1] * 6, "goal_scale": [2.0, 2.0]}
    kw = dict(progress=False, amp="off", device="cpu", epochs=1)
    train_stage(
        "swae",
        TrainOptions(**kw, batch_size=32, arch='{"latent_dim": 16, "channels": [4, 4, 4, 4, 4]}'),
        cache,
        tmp_path / "swae",
        stats=stats,
    )
    train_stage(
        "verticoder",
        TrainOptions(
            **kw,
            batch_size=16,
            swae=str(tmp_path / "swae/model"),
            arch='{"d_model": 16, "n_heads": 2, "d_ff": 32, "n_layers": 1}',
        ),
        cache,
        tmp_path / "vc",
        stats=stats,
    )
    return data, cache, stats, kw


def test_window_cache_dedupes_and_reconstructs_windows():
    from _train_toy import SyntheticFullWindows

    from vertiplan.data.cache import CachedWindows, build_window_cache

    data = SyntheticFullWindows(40)
    cache = build_window_cache(data, progress=False)
    # consecutive windows share 19 patches: 40 windows hold 40 + 20 distinct patches, not 40 * 21
    assert cache.patches.shape[0] == 60
    full = CachedWindows(cache, with_patches=True)
    last = CachedWindows(cache, last_patch_only=True, next_patch=True)
    for i in (0, 17, 39):
        s = data[i]
        assert torch.equal(full[i]["patches"], s["patches"])
        assert torch.equal(full[i]["next_patch"], s["next_patch"])
        assert torch.equal(last[i]["patches"][-1], s["patches"][-1])
        assert torch.equal(full[i]["target_delta"], s["target_delta"])


def test_latent_and_ctx_caches_give_the_models_own_loss(tmp_path):
    from vertiplan.data.cache import CachedWindows
    from vertiplan.models.heads import FKD, IKD, PR
    from vertiplan.models.registry import load_finished
    from vertiplan.models.stages import encode_patches, window_ctx

    data, cache, stats, _ = _tiny_vc_stack(tmp_path)
    vc = load_finished(tmp_path / "vc/model", "verticoder").eval()
    lat = encode_patches(vc.swae, cache.patches, progress=False)
    idx = list(range(12))
    full = collate([data[i] for i in idx])
    cached = collate([CachedWindows(cache, latents=lat, next_patch=True)[i] for i in idx])
    assert "patches" not in cached  # the models read the latents in place of the patches
    torch.manual_seed(3)  # the pretext's random masking must see the same RNG stream
    direct = vc.loss(full)[0]
    torch.manual_seed(3)
    from_latents = vc.loss(cached)[0]
    torch.testing.assert_close(from_latents, direct, rtol=1e-5, atol=1e-6)
    for cls in (FKD, IKD, PR):
        head = cls(vc, frozen=True, stats=stats).eval()
        ref = head.loss(full)[0]
        torch.testing.assert_close(head.loss(cached)[0], ref, rtol=1e-5, atol=1e-6)
        ctx = window_ctx(head, CachedWindows(cache, latents=lat), progress=False)[idx]
        torch.testing.assert_close(head.loss({**cached, "ctx": ctx})[0], ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="frozen"):
        FKD(vc, frozen=False).loss({**cached, "ctx": ctx})


def test_frozen_head_leaves_backbone_and_finetune_changes_it(tmp_path):
    from vertiplan.models.registry import TrainOptions, load_finished, load_trained
    from vertiplan.models.stages import train_stage

    data, cache, stats, kw = _tiny_vc_stack(tmp_path)
    vc = load_finished(tmp_path / "vc/model", "verticoder")
    bb = str(tmp_path / "vc/model")
    frozen = train_stage("fkd", TrainOptions(**kw, backbone=bb), cache, tmp_path / "f", stats=stats)
    fine = train_stage(
        "fkd", TrainOptions(**kw, backbone=bb, finetune=True), cache, tmp_path / "t", stats=stats
    )
    ref = vc.state_dict()
    for name, t in frozen.module.backbone.state_dict().items():
        assert torch.equal(t, ref[name]), name
    moved = [
        n
        for n, t in fine.module.backbone.state_dict().items()
        if not n.startswith("swae.") and not torch.equal(t, ref[n])
    ]
    assert moved, "fine-tuning did not change the backbone"
    for n, t in fine.module.backbone.swae.state_dict().items():  # the SWAE stays frozen either way
        assert torch.equal(t, vc.swae.state_dict()[n]), n
    # the exported checkpoint reloads to the same weights
    again = load_trained(tmp_path / "t/model")
    for n, t in fine.module.state_dict().items():
        assert torch.equal(again.state_dict()[n], t), n


def test_last_patch_view_gives_e2e_and_wmvct_their_full_window_loss():
    from _train_toy import SyntheticFullWindows

    from vertiplan.data.cache import CachedWindows, build_window_cache
    from vertiplan.models.e2e import E2E
    from vertiplan.models.wmvct import WMVCT

    data = SyntheticFullWindows(16)
    cache = build_window_cache(data, progress=False)
    full = collate([data[i] for i in range(16)])
    view = collate([CachedWindows(cache, last_patch_only=True, next_patch=True)[i] for i in range(16)])
    torch.manual_seed(0)
    for m in (
        E2E.from_stats({"delta_scale": [0.1] * 6}, width=4),
        WMVCT.from_stats({"delta_scale": [0.1] * 6}),
    ):
        m.eval()
        torch.testing.assert_close(m.loss(view)[0], m.loss(full)[0])


def test_stage_errors_are_clear(tmp_path):
    from _train_toy import SyntheticFullWindows

    from vertiplan.models.registry import TrainOptions
    from vertiplan.models.stages import train_stage

    data = SyntheticFullWindows(40)
    with pytest.raises(ValueError, match="--swae"):
        train_stage("verticoder", TrainOptions(progress=False), data, tmp_path / "a")
    with pytest.raises(ValueError, match="--backbone"):
        train_stage("ikd", TrainOptions(progress=False), data, tmp_path / "b")
    with pytest.raises(ValueError, match="unknown stage"):
        train_stage("gpt", TrainOptions(), data, tmp_path / "c")
    with pytest.raises(ValueError, match="--arch"):
        train_stage("swae", TrainOptions(arch="{nope"), data, tmp_path / "d")
    tiny = '{"latent_dim": 16, "channels": [4, 4, 4, 4, 4]}'
    train_stage(
        "swae",
        TrainOptions(progress=False, arch=tiny, batch_size=8),
        data,
        tmp_path / "s",
        stop_after=1,
    )  # a run killed after one step
    with pytest.raises(ValueError, match="unfinished training run"):
        train_stage(
            "verticoder",
            TrainOptions(progress=False, swae=str(tmp_path / "s/model")),
            data,
            tmp_path / "v",
        )
    with pytest.raises(ValueError, match="--resume"):
        train_stage("swae", TrainOptions(resume=True), data, tmp_path / "e")
    with pytest.raises(ValueError, match="unknown training option"):
        TrainOptions.from_dict({"colour": "red"})


def test_resume_reads_states_written_through_a_wrapper_module(tmp_path):
    """Training states written while the stages trained a wrapper (weights under one more "model."
    prefix) still resume: a finished run of that kind is reused, not refused."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    data = SyntheticWindows(64)
    done = fit(_model(), data, tmp_path, _cfg(epochs=1), stage="toy")
    path = tmp_path / "train_state.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    wrapped = {("model." + k if k.startswith("model.") else k): v for k, v in tensors.items()}
    save_file(wrapped, str(path), metadata=meta)
    again = fit(_model(seed=4), data, tmp_path, _cfg(epochs=1), stage="toy")
    assert again.resumed and again.steps == done.steps
    _assert_same(_weights(done.module), _weights(again.module))
    bad = {("model.x" + k[5:] if k.startswith("model.") else k): v for k, v in tensors.items()}
    save_file(bad, str(path), metadata=meta)
    with pytest.raises(ValueError, match="does not fit"):
        fit(_model(), data, tmp_path, _cfg(epochs=1), stage="toy")
