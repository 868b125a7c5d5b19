"""Training loop shared by every vertiplan model stage (``vertiplan train STAGE ...``).

One loop trains anything with ``loss(batch: dict) -> (Tensor, dict[str, float])``:

- AdamW (weight decay on matrices only), linear warm-up then cosine decay of the learning rate
  (computed from the global step, so there is no scheduler object to save), gradient clipping;
- a tqdm progress bar with the running loss, a JSON-lines log ``OUT/log.jsonl``;
- a checkpoint at the end of every epoch (and every ``save_every`` steps, and on SIGTERM/Ctrl-C):
  the module's weights go through ``vertiplan.models.checkpoint`` (``OUT/model.safetensors`` +
  ``OUT/model.json``) and the full training state (weights, AdamW moments, step counters, the torch /
  numpy / python RNG states, the AMP choice) goes to ``OUT/train_state.safetensors`` +
  ``OUT/train_state.json`` (:mod:`vertiplan.models.train_state`) -- tensors in safetensors, scalars
  in JSON, no pickle anywhere;
- resume: if ``OUT`` holds a training state, training continues at the same epoch and step, with the
  same data order and RNG streams, so a run killed and resumed ends with the same weights as an
  uninterrupted one (bit-exact on the same machine and thread count);
- ``amp="auto"``: on CPU, time a few steps with and without bf16 autocast on a copy of the module and
  keep the faster (the choice is logged and saved, so a resumed run keeps it); on CUDA, bf16 when the
  card supports it. Being a timing, the choice can differ between machines or loads: pass
  ``amp="off"`` or ``"bf16"`` when two fresh runs must give bit-identical weights;
- data-parallel training under ``torchrun`` (gloo on CPU, nccl on CUDA) with a
  ``DistributedSampler``; ``batch_size`` is the GLOBAL batch (split across processes), so results do
  not depend on the number of processes more than floating point does. Only rank 0 writes files.

:class:`Trainer` holds one run (resume, step, epoch, checkpoint); :func:`fit` runs it. Under torchrun
the entry point is ``torchrun --nproc_per_node N -m vertiplan.cli.train STAGE ...``.

This module is the loop's public face; its parts live by job in :mod:`~vertiplan.models.train_config`
(settings, result), :mod:`~vertiplan.models.train_steps` (schedule, optimiser, AMP, seeding,
processes), :mod:`~vertiplan.models.trainer` (the run) and :mod:`~vertiplan.models.train_state`
(the saved state).
"""

from __future__ import annotations

from vertiplan.data.cache import (
    collate,
)
from vertiplan.models.train_config import (
    LOG_NAME,
    MODEL_STEM,
    RESULT_KEYS,
    TrainConfig,
    TrainResult,
    resolve_device,
)
from vertiplan.models.train_state import (
    gather_rngs,
    load_train_state,
    optimizer_from_flat,
    rng_state,
    save_train_state,
    set_rng_state,
)
from vertiplan.models.train_steps import (
    LossForward,
    amp_autocast,
    choose_amp,
    count_parameters,
    data_fingerprint,
    dist_info,
    init_distributed,
    lr_at,
    make_optimizer,
    seed_everything,
    to_device,
)
from vertiplan.models.trainer import (
    Trainer,
    fit,
)

__all__ = [
    "amp_autocast",
    "choose_amp",
    "collate",
    "count_parameters",
    "data_fingerprint",
    "dist_info",
    "fit",
    "gather_rngs",
    "init_distributed",
    "load_train_state",
    "LOG_NAME",
    "LossForward",
    "lr_at",
    "make_optimizer",
    "MODEL_STEM",
    "optimizer_from_flat",
    "resolve_device",
    "RESULT_KEYS",
    "rng_state",
    "save_train_state",
    "seed_everything",
    "set_rng_state",
    "to_device",
    "TrainConfig",
    "Trainer",
    "TrainResult",
]
