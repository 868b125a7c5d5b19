"""The shipped default weights (models/weights/): exporting trained runs into them, and the compact
form of a frozen head (the head alone, a few kB, referring to the backbone checkpoint beside it).

``vertiplan train export --runs RUNS --weights models/weights`` (models/weights/TRAIN.sh) runs
:func:`export_weights`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from vertiplan.models.checkpoint import CheckpointError, load_checkpoint, read_config, save_checkpoint
from vertiplan.models.heads import BC, HEADS, HeadModel
from vertiplan.models.registry import load_trained

_WRITTEN_BY_SAVE = ("tensors", "weights_sha256", "format_version", "storage_dtype")
"""Config entries :func:`save_checkpoint` writes itself (dropped when a config is copied)."""


class _HeadPart(nn.Module):
    """The parameters of a head model that are not its backbone (the MLP head, BC's goal scale),
    sharing storage with the model: loading into it loads into the model."""

    def __init__(self, model: HeadModel) -> None:
        super().__init__()
        self.head = model.head
        if isinstance(model, BC):
            self.register_buffer("goal_scale", model.goal_scale)


def _copied_config(stem: str | Path) -> dict[str, Any]:
    return {k: v for k, v in read_config(stem).items() if k not in _WRITTEN_BY_SAVE}


def save_head_only(
    stem: str | Path, model: HeadModel, backbone_name: str, weights_dir: Path, **kw: Any
) -> None:
    """Write a frozen head model as its head alone (a few kB), referring to the full checkpoint
    ``weights_dir/backbone_name`` whose backbone it was trained on (checked by hash on load).
    ``kw`` goes to :func:`save_checkpoint` (e.g. ``dtype="fp16"``)."""
    if not isinstance(model, HeadModel) or not model.frozen:
        raise ValueError("only a frozen head can be stored without its backbone")
    # a head loaded from a checkpoint carries its config (data hash, training settings): keep it
    loaded = getattr(model, "checkpoint_config", {})
    cfg = {k: v for k, v in loaded.items() if k not in _WRITTEN_BY_SAVE}
    cfg.update(
        arch=model.arch(),
        stats=model.stats(),
        head_only=True,
        backbone_weights=backbone_name,
        backbone_sha256=read_config(weights_dir / backbone_name)["weights_sha256"],
    )
    save_checkpoint(stem, _HeadPart(model), cfg, **kw)


def load_head(stem: str | Path, device: str | torch.device = "cpu") -> HeadModel:
    """Load a head model saved by :func:`save_head_only` (its backbone comes from the checkpoint
    named in its config, next to it) or a full head checkpoint. Returns the model in eval mode."""
    stem = Path(stem)
    cfg = read_config(stem)
    if not cfg.get("head_only"):
        return load_trained(stem, device=device).eval()
    bstem = stem.parent / cfg["backbone_weights"]
    if read_config(bstem).get("weights_sha256") != cfg.get("backbone_sha256"):
        raise CheckpointError(f"{stem}: its backbone checkpoint {bstem} has changed (weights hash differs)")
    backbone = load_trained(bstem)
    if isinstance(backbone, HeadModel):  # the backbone of a full head checkpoint (e.g. the FKD model)
        backbone = backbone.backbone
    kind = cfg["arch"]["kind"]
    head_cfg = cfg["arch"].get("head", {})
    kw = {"hidden": tuple(head_cfg["hidden"])} if "hidden" in head_cfg else {}
    built: list[HeadModel] = []

    def build(c: dict[str, Any]) -> nn.Module:
        model = HEADS[kind](
            backbone, frozen=True, stats=c.get("stats"), dropout=head_cfg.get("dropout", 0.1), **kw
        )
        built.append(model)
        return _HeadPart(model)

    load_checkpoint(stem, build)
    model = built[0].to(device).eval()
    model.checkpoint_config = cfg
    return model


def export_weights(
    runs_dir: str | Path, weights_dir: str | Path, fkd_run: str = "fkd_finetune"
) -> dict[str, int]:
    """Copy the shipped defaults from a training-runs folder (benchmarks/models.py layout) into
    ``weights_dir`` in fp16: swae, verticoder (the FKD model ``fkd_run``), verticoder_pretext (when
    the FKD model was fine-tuned, the backbone the frozen heads sit on), verticoder_ikd/_bc/_pr (head
    only), e2e (FKD), tal, wmvct. Returns file sizes in bytes."""
    runs, wd = Path(runs_dir), Path(weights_dir)
    wd.mkdir(parents=True, exist_ok=True)

    def full(run: str, name: str) -> None:
        cfg = _copied_config(runs / run / "model")
        cfg["exported_from"] = run
        save_checkpoint(wd / name, load_trained(runs / run / "model"), cfg, dtype="fp16")

    full("swae", "swae")
    full(fkd_run, "verticoder")
    base = "verticoder"
    if load_trained(runs / fkd_run / "model").frozen is False:
        full("vc", "verticoder_pretext")
        base = "verticoder_pretext"
    for h in ("ikd", "bc", "pr"):
        head = load_trained(runs / f"{h}_frozen" / "model")
        save_head_only(wd / f"verticoder_{h}", head, base, wd, dtype="fp16")
    full("e2e_fkd", "e2e")
    full("tal", "tal")
    full("wmvct", "wmvct")
    return {p.name: p.stat().st_size for p in sorted(wd.iterdir()) if p.suffix in (".safetensors", ".json")}
