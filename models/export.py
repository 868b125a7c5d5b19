"""The shipped default weights (models/weights/): exporting trained runs into them, and the compact
form of a frozen head (the head alone, a few kB, referring to the backbone checkpoint beside it).

``vertiplan train export --runs RUNS --weights models/weights`` (models/weights/TRAIN.sh) runs
:func:`export_weights`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vertiplan.models.checkpoint import CheckpointError, load_checkpoint, read_config, save_checkpoint
from vertiplan.models.heads import BC, HEADS, HeadModel, build_from_config
from vertiplan.models.registry import check_finished, load_trained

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


class _WithoutSWAE(nn.Module):
    """The parameters of a fine-tuned head model except its frozen SWAE (the backbone's transformer,
    tokens, stats and the head), sharing storage with the model: loading into it loads into the model.
    The SWAE stays frozen while a head fine-tunes (:meth:`HeadModel.set_frozen`), so it is bit for bit
    the shipped ``swae`` checkpoint and need not be stored again (7.3 of 9 MB in fp16)."""

    def __init__(self, model: HeadModel) -> None:
        super().__init__()
        self.backbone = model.backbone.without_swae()
        self.head = model.head
        if isinstance(model, BC):
            self.register_buffer("goal_scale", model.goal_scale)


def save_finetuned_head(
    stem: str | Path, model: HeadModel, swae_name: str, weights_dir: Path, **kw: Any
) -> None:
    """Write a fine-tuned head model (its own fine-tuned backbone + head) without its frozen SWAE,
    which it takes from the SWAE checkpoint ``weights_dir/swae_name`` (checked by hash on load, and
    against the model's own SWAE now). ``kw`` goes to :func:`save_checkpoint` (e.g. ``dtype="fp16"``)."""
    if not isinstance(model, HeadModel) or model.frozen:
        raise ValueError("save_finetuned_head stores a fine-tuned head (frozen=False); use save_head_only")
    swae = load_trained(Path(weights_dir) / swae_name)
    if not same_up_to_fp16(swae.state_dict(), model.backbone.swae.state_dict()):
        raise ValueError(f"{weights_dir}/{swae_name} is not the SWAE inside this model (weights differ)")
    cfg = _partial_config(
        model,
        without_swae=True,
        swae_weights=swae_name,
        swae_sha256=read_config(Path(weights_dir) / swae_name)["weights_sha256"],
    )
    save_checkpoint(stem, _WithoutSWAE(model), cfg, **kw)


def _partial_config(model: HeadModel, **refs: Any) -> dict[str, Any]:
    """The config of a checkpoint holding part of ``model``: the config it was loaded with (data hash,
    training settings; a head loaded from a checkpoint carries it) less what save_checkpoint writes,
    its arch and stats, and ``refs`` (which checkpoint the missing part comes from, and its hash)."""
    loaded = getattr(model, "checkpoint_config", {})
    cfg = {k: v for k, v in loaded.items() if k not in _WRITTEN_BY_SAVE}
    cfg.update(arch=model.arch(), stats=model.stats(), **refs)
    return cfg


def same_up_to_fp16(ref: dict[str, torch.Tensor], own: dict[str, torch.Tensor]) -> bool:
    """The same tensors, ``own``'s floats rounded to fp16 (how shipped checkpoints store them)."""
    if set(ref) != set(own):
        return False
    for k, r in ref.items():
        o = own[k].to(torch.float16).to(r.dtype) if own[k].is_floating_point() else own[k]
        if not torch.equal(r.to(torch.float16).to(r.dtype) if r.is_floating_point() else r, o):
            return False
    return True


def _referenced(stem: Path, cfg: dict[str, Any], key: str, label: str) -> tuple[Path, nn.Module]:
    """The checkpoint a partial head checkpoint ``stem`` refers to (``cfg[key + "_weights"]``, next to
    it) and its model; refused when its weights hash is not the one recorded at save time."""
    ref = stem.parent / cfg[f"{key}_weights"]
    if read_config(ref).get("weights_sha256") != cfg.get(f"{key}_sha256"):
        raise CheckpointError(f"{stem}: its {label} checkpoint {ref} has changed (weights hash differs)")
    return ref, load_trained(ref)


def _load_part(
    stem: Path,
    cfg: dict[str, Any],
    device: str | torch.device,
    make: Callable[[dict[str, Any]], HeadModel],
    part: Callable[[HeadModel], nn.Module],
) -> HeadModel:
    """Load ``stem``, which holds ``part(model)`` of the head model ``make(config)`` builds (the rest
    filled in by ``make``), -> the whole model in eval mode on ``device``, carrying ``cfg``."""
    built: list[HeadModel] = []

    def build(c: dict[str, Any]) -> nn.Module:
        built.append(make(c))
        return part(built[-1])

    load_checkpoint(stem, build)
    model = built[0].to(device).eval()
    model.checkpoint_config = cfg
    return model


def _load_without_swae(stem: Path, cfg: dict[str, Any], device: str | torch.device) -> HeadModel:
    sstem, swae = _referenced(stem, cfg, "swae", "SWAE")

    def make(c: dict[str, Any]) -> HeadModel:
        model = build_from_config(c)
        if not isinstance(model, HeadModel) or model.frozen:
            raise CheckpointError(f"{stem}: without_swae holds a fine-tuned head model, not {c['arch']}")
        try:
            model.backbone.swae.load_state_dict(swae.state_dict(), strict=True)
        except RuntimeError as e:
            raise CheckpointError(f"{stem}: the SWAE {sstem} does not fit its backbone: {e}") from e
        return model

    return _load_part(stem, cfg, device, make, _WithoutSWAE)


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
    cfg = _partial_config(
        model,
        head_only=True,
        backbone_weights=backbone_name,
        backbone_sha256=read_config(weights_dir / backbone_name)["weights_sha256"],
    )
    save_checkpoint(stem, _HeadPart(model), cfg, **kw)


def load_head(stem: str | Path, device: str | torch.device = "cpu") -> HeadModel:
    """Load a head model saved by :func:`save_head_only` (its backbone comes from the checkpoint
    named in its config, next to it), by :func:`save_finetuned_head` (its own fine-tuned backbone, the
    SWAE from the checkpoint named in its config) or a full head checkpoint. Returns the model in eval
    mode. A referenced checkpoint whose hash differs from the one recorded is refused
    (:class:`CheckpointError`): a head is only valid on the backbone it was trained with."""
    stem = Path(stem)
    cfg = read_config(stem)
    if cfg.get("without_swae"):
        return _load_without_swae(stem, cfg, device)
    if not cfg.get("head_only"):
        return load_trained(stem, device=device).eval()  # a full checkpoint
    _, backbone = _referenced(stem, cfg, "backbone", "backbone")
    if isinstance(backbone, HeadModel):  # the backbone of a full head checkpoint (e.g. the FKD model)
        backbone = backbone.backbone
    kind = cfg["arch"]["kind"]
    head_cfg = cfg["arch"].get("head", {})
    kw = {"hidden": tuple(head_cfg["hidden"])} if "hidden" in head_cfg else {}

    def make(c: dict[str, Any]) -> HeadModel:
        return HEADS[kind](
            backbone, frozen=True, stats=c.get("stats"), dropout=head_cfg.get("dropout", 0.1), **kw
        )

    return _load_part(stem, cfg, device, make, _HeadPart)


def export_weights(
    runs_dir: str | Path, weights_dir: str | Path, fkd_run: str = "fkd_finetune"
) -> dict[str, int]:
    """Copy the shipped defaults from a training-runs folder (benchmarks/models.py layout) into
    ``weights_dir`` in fp16: swae, verticoder (the FKD model ``fkd_run``), verticoder_pretext (when
    the FKD model was fine-tuned, the backbone the frozen heads sit on), verticoder_ikd_frozen /
    verticoder_bc / verticoder_pr (head only), e2e (FKD), e2e_bc (when the run exists), tal, wmvct.
    Returns file sizes in bytes.
    The fine-tuned IKD (``verticoder_ikd``) is exported by :func:`export_finetuned_head`."""
    runs, wd = Path(runs_dir), Path(weights_dir)
    # every run this export reads, checked before anything is written into ``weights_dir``
    needed = ["swae", fkd_run, "ikd_frozen", "bc_frozen", "pr_frozen", "e2e_fkd", "tal", "wmvct"]
    if not runs.is_dir():
        raise ValueError(f"training runs folder {str(runs)!r} does not exist")
    missing = [r for r in needed if not (runs / r / "model.json").is_file()]
    if missing:
        raise ValueError(
            f"training runs folder {str(runs)!r} lacks the run(s) {', '.join(missing)} (model.json)"
        )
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
        # the frozen IKD head ships as verticoder_ikd_frozen: the default IKD is the fine-tuned one
        # (export_finetuned_head, TRAIN.sh step 5)
        name = "verticoder_ikd_frozen" if h == "ikd" else f"verticoder_{h}"
        save_head_only(wd / name, head, base, wd, dtype="fp16")
    full("e2e_fkd", "e2e")
    if (runs / "e2e_bc" / "model.json").is_file():  # the e2e-bc pipeline's policy (TRAIN.sh lane B)
        full("e2e_bc", "e2e_bc")
    full("tal", "tal")
    full("wmvct", "wmvct")
    return {p.name: p.stat().st_size for p in sorted(wd.iterdir()) if p.suffix in (".safetensors", ".json")}


def export_finetuned_head(run_stem: str | Path, dest_stem: str | Path, swae_name: str = "swae") -> int:
    """Copy the fine-tuned head run ``run_stem`` (e.g. ``RUNS/ikd_finetune/model``) to ``dest_stem``
    (e.g. ``models/weights/verticoder_ikd``) in fp16 without its SWAE (:func:`save_finetuned_head`;
    the SWAE is ``swae_name`` beside ``dest_stem``). Returns the weights file's size in bytes."""
    check_finished(run_stem)
    dest = Path(dest_stem)
    model = load_trained(run_stem)
    if not isinstance(model, HeadModel):
        raise ValueError(f"{run_stem} is not a VertiCoder head model")
    model.checkpoint_config = {**_copied_config(run_stem), "exported_from": str(run_stem)}
    save_finetuned_head(dest, model, swae_name, dest.parent, dtype="fp16")
    return dest.with_name(dest.name + ".safetensors").stat().st_size


def export_checkpoint(run_stem: str | Path, dest_stem: str | Path) -> int:
    """Copy a finished run's checkpoint (any stage's ``RUN/model``) to ``dest_stem`` in fp16, its config
    kept and ``exported_from`` added (e.g. a multi-step-trained TAL as ``models/weights/tal-ms``).
    Returns the weights file's size in bytes."""
    check_finished(run_stem)
    cfg = {**_copied_config(run_stem), "exported_from": str(run_stem)}
    save_checkpoint(dest_stem, load_trained(run_stem), cfg, dtype="fp16")
    dest = Path(dest_stem)
    return dest.with_name(dest.name + ".safetensors").stat().st_size
