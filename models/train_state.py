"""A training run's full state as ``OUT/train_state.safetensors`` + ``OUT/train_state.json``: the
module's weights, the optimiser's moments and the torch / numpy / python RNG states as tensors, the
counters, configuration and optimiser scalars as JSON -- no pickle anywhere. The JSON is written
last and names the global step stored in the safetensors metadata, so a kill between the two writes
is detected on load.
"""

from __future__ import annotations

import json
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from vertiplan.files import atomic_path, atomic_write_text

STATE_STEM = "train_state"
STATE_FORMAT = 1


def rng_state() -> tuple[dict[str, Tensor], dict[str, Any]]:
    """This process's torch / numpy / python (and CUDA) RNG states as (tensors, JSON scalars)."""
    tensors = {"rng.torch": torch.get_rng_state().clone()}
    np_state = np.random.get_state()  # noqa: NPY002
    tensors["rng.numpy.keys"] = torch.from_numpy(np.asarray(np_state[1], dtype=np.uint32).view(np.int32))
    py_state = random.getstate()
    tensors["rng.python"] = torch.tensor(py_state[1], dtype=torch.int64)
    scalars = {
        "numpy": [str(np_state[0]), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [int(py_state[0]), py_state[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s.clone()
    return tensors, scalars


def set_rng_state(tensors: Mapping[str, Tensor], scalars: Mapping[str, Any], prefix: str = "rng.") -> None:
    """Restore the RNG states saved by :func:`rng_state` (tensor names under ``prefix``)."""
    torch.set_rng_state(tensors[prefix + "torch"].to(torch.uint8).cpu())
    name, pos, has_gauss, gauss = scalars["numpy"]
    keys = tensors[prefix + "numpy.keys"].numpy().view(np.uint32)
    np.random.set_state((name, keys, int(pos), int(has_gauss), float(gauss)))  # noqa: NPY002
    version, gauss_next = scalars["python"]
    random.setstate((int(version), tuple(int(v) for v in tensors[prefix + "python"].tolist()), gauss_next))
    cuda = [k for k in tensors if k.startswith(prefix + "cuda.")]
    if cuda and torch.cuda.is_available():
        states = [tensors[f"{prefix}cuda.{i}"].to(torch.uint8).cpu() for i in range(len(cuda))]
        torch.cuda.set_rng_state_all(states[: torch.cuda.device_count()])


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """An optimiser's state dict as ("optim.<param>.<name>" tensors, JSON-able groups and scalars)."""
    sd = opt.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"optim.{pid}.{k}"] = v.detach().clone().contiguous().cpu()
            else:
                scalars[f"{pid}.{k}"] = v
    groups = []
    for g in sd["param_groups"]:
        gg = {}
        for k, v in g.items():
            gg[k] = list(v) if isinstance(v, tuple) else v
        groups.append(gg)
    return tensors, {"param_groups": groups, "state_scalars": scalars}


def optimizer_from_flat(
    opt: torch.optim.Optimizer, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]
) -> None:
    """Load what :func:`optimizer_to_flat` gave into ``opt`` (the same parameters)."""
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if not key.startswith("optim."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    for key, v in meta["state_scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    groups = []
    for g in meta["param_groups"]:
        gg = dict(g)
        if "betas" in gg:
            gg["betas"] = tuple(gg["betas"])
        groups.append(gg)
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_train_state(
    out: Path,
    module: nn.Module,
    opt: torch.optim.Optimizer,
    info: dict[str, Any],
    rank_rngs: list[tuple[dict[str, Tensor], dict[str, Any]]] | None = None,
) -> None:
    """Write ``out/train_state.safetensors`` (weights, optimiser moments, RNG states) and
    ``out/train_state.json`` (counters, config, optimiser scalars). The JSON is written last and names
    the global step stored in the safetensors metadata, so a kill between the two writes is detected."""
    tensors = {f"model.{k}": v.detach().clone().contiguous().cpu() for k, v in module.state_dict().items()}
    opt_t, opt_meta = optimizer_to_flat(opt)
    tensors.update(opt_t)
    if rank_rngs is None:
        rank_rngs = [rng_state()]
    rng_scalars = []
    for r, (rt, rs) in enumerate(rank_rngs):
        for k, v in rt.items():
            tensors[f"rank{r}.{k}"] = v
        rng_scalars.append(rs)
    step = str(info["global_step"])
    with atomic_path(out / f"{STATE_STEM}.safetensors") as tmp:
        save_file(tensors, str(tmp), metadata={"global_step": step})
    state = {**info, "format": STATE_FORMAT, "optimizer": opt_meta, "rng": rng_scalars}
    atomic_write_text(out / f"{STATE_STEM}.json", json.dumps(state, indent=1, sort_keys=True))


def load_train_state(out: Path) -> tuple[dict[str, Tensor], dict[str, Any]] | None:
    """Read a training state written by :func:`save_train_state`; None when ``out`` has none.

    Raises ValueError when the two files disagree (a write was interrupted) or the format is unknown.
    """
    jpath, spath = out / f"{STATE_STEM}.json", out / f"{STATE_STEM}.safetensors"
    if not jpath.is_file() and not spath.is_file():
        return None
    if not (jpath.is_file() and spath.is_file()):
        raise ValueError(f"incomplete training state in {out}: need both {jpath.name} and {spath.name}")
    meta = json.loads(jpath.read_text())
    if meta.get("format") != STATE_FORMAT:
        raise ValueError(f"{jpath}: unknown training-state format {meta.get('format')!r}")
    with safe_open(str(spath), framework="pt") as f:
        step = (f.metadata() or {}).get("global_step")
    if step != str(meta["global_step"]):
        raise ValueError(
            f"{out}: {spath.name} is at step {step} but {jpath.name} at step {meta['global_step']} "
            "(a checkpoint write was interrupted); delete both to start over"
        )
    return load_file(str(spath)), meta


def gather_rngs(world: int) -> list[tuple[dict[str, Tensor], dict[str, Any]]]:
    """Every rank's RNG state, on every rank (in-memory object exchange, nothing written)."""
    mine = rng_state()
    if world == 1:
        return [mine]
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, mine)
    return gathered
