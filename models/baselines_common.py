"""The E2E, TAL and WM-VCT baselines as a family: rebuilding one from its checkpoint's ``arch``,
loading its checkpoint, and the ``load_dynamics`` builder of the shipped ones. The pieces the three
share (stats, batch access, the ``Dynamics`` wrapper, the module base) are
:mod:`vertiplan.models.baseline_base`, re-exported here."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import nn

from vertiplan.models.baseline_base import (
    DTYPES,
    BaselineModule,
    Crop,
    ModelDynamics,
    check_delta_scale,
    delta_scale_from,
    need,
    network_autocast,
    state_history,
)
from vertiplan.models.checkpoint import load_checkpoint, read_config
from vertiplan.models.e2e import E2E
from vertiplan.models.tal import TAL
from vertiplan.models.wmvct import WMVCT

__all__ = [
    "DTYPES",
    "BaselineModule",
    "Crop",
    "ModelDynamics",
    "build_baseline",
    "check_delta_scale",
    "delta_scale_from",
    "load_baseline",
    "load_default_dynamics",
    "need",
    "network_autocast",
    "state_history",
]


def build_baseline(arch: Mapping[str, Any], stats: Mapping[str, Any] | None = None) -> nn.Module:
    """Rebuild an E2E / TAL / WM-VCT module from its ``arch()`` dict (a checkpoint's ``config["arch"]``);
    ``stats`` (``delta_scale``), when given, override the normalisation stored in ``arch``."""
    kinds = {cls.kind: cls for cls in (E2E, TAL, WMVCT)}
    if not isinstance(arch, Mapping) or arch.get("kind") not in kinds or "config" not in arch:
        raise ValueError(f"arch must be a dict with kind in {sorted(kinds)} and a 'config', got {arch!r}")
    cls = kinds[arch["kind"]]
    if not isinstance(arch["config"], Mapping):
        raise ValueError(
            f"arch.config: {cls.config_cls.__name__} must be a JSON object, got {arch['config']!r}"
        )
    if stats is not None and not isinstance(stats, Mapping):
        raise ValueError(f"stats must be an object, got {stats!r}")
    cfg = dict(arch["config"])
    if stats is not None and "delta_scale" in stats:
        cfg["delta_scale"] = delta_scale_from(stats)
    if stats is not None and "goal_scale" in stats and "goal_scale" in cfg:
        cfg["goal_scale"] = [float(v) for v in stats["goal_scale"]]
    return cls(cls.config_cls.from_dict(cfg))


def load_baseline(path_stem: Any, device: Any = "cpu", kind: str | None = None) -> nn.Module:
    """Load an E2E / TAL / WM-VCT checkpoint (``<stem>.safetensors`` + ``<stem>.json``) written by
    ``vertiplan.models.checkpoint.save_checkpoint``; ``kind`` (optional) must match ``arch.kind``."""
    expect = {"arch": {"kind": kind}} if kind else None
    module = load_checkpoint(
        path_stem, lambda c: build_baseline(c["arch"], c.get("stats")), expect=expect, device=device
    )
    return module.eval()


def load_default_dynamics(
    stem: Any, device: Any = "cpu", dtype: str = "fp32", **kwargs: Any
) -> ModelDynamics:
    """``vertiplan.models.load_dynamics`` builder for the "e2e", "tal" and "wmvct" models: the
    checkpoint at ``stem`` as a Dynamics on ``device``. The checkpoint's own ``arch.kind`` says which
    model it is (not its file name: a user's ``vertiplan train tal --out RUN`` writes ``RUN/model``)."""
    if kwargs:
        raise ValueError(f"unexpected options for a baseline default: {sorted(kwargs)}")
    arch = read_config(stem).get("arch")
    kind = arch.get("kind") if isinstance(arch, dict) else None
    if kind not in ("e2e", "tal", "wmvct"):
        raise ValueError(
            f"checkpoint {stem} holds a {kind!r} model (arch.kind), not an E2E / TAL / WM-VCT one"
        )
    return load_baseline(stem, "cpu", kind=kind).dynamics(device, dtype=dtype)
