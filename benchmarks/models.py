"""The VertiCoder paper's tables, reproduced on vertiplan's simulated data, plus multi-step FKD accuracy.

1. Table I: rows E2E-18 (ResNet-18 + MLP), VertiCoder frozen (heads only), VertiCoder fine-tuned;
   columns learnable / total parameters (M), FKD / IKD / BC train and test MSE on normalised targets,
   PR test PSNR (dB). Test = the dataset's test split (episodes on held-out terrain seeds).
2. Ablations (FKD train / test MSE, PR test PSNR; frozen heads): pretext mask ratio 75% vs 90%,
   token order sequential vs interleaved.
3. Multi-step FKD accuracy of every forward model (VertiCoder FKD frozen and fine-tuned, E2E-18 FKD,
   TAL, WM-VCT, the kinematic model, constant velocity): mean position (m) and orientation (deg)
   error after 1, 5, 10, 20 autoregressive steps of ``Dynamics.rollout`` from real held-out states
   with the recorded actions.

Every model is trained here with the library's own stages (:func:`vertiplan.models.stages.train_stage`,
what ``vertiplan train`` runs) into ``--runs`` (resumable: an interrupted benchmark continues, and
runs already complete with the same settings -- e.g. from models/weights/TRAIN.sh -- are reused).

    .venv/bin/python benchmarks/models.py --data /work/data/sim_v1 --runs /work/runs/sim_v1
    .venv/bin/python benchmarks/models.py --quick     # tiny collect + tiny models, < 1 min: tests the script

Writes benchmarks/results/models_table1.{json,md,png}, models_ablations.* and models_multistep.*
(``--out`` to write elsewhere).

``--sections ranking --branched DATASET``: the planning-aware metric instead (benchmarks/ranking.py):
how each shipped model ranks the samples MPPI draws, against MuJoCo, on a held-out branched dataset
(``vertiplan collect --branched --split heldout``); writes models_ranking.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from benchmarks._common import write_results  # noqa: E402
from vertiplan.data.cache import CachedWindows, build_window_cache, episode_maps  # noqa: E402
from vertiplan.models.common import psnr  # noqa: E402
from vertiplan.models.evaluate import (  # noqa: E402
    ConstantVelocity,
    episodes_of,
    multistep_errors,
    start_points,
    task_mse,
)
from vertiplan.models.heads import HeadModel  # noqa: E402
from vertiplan.models.registry import TrainOptions  # noqa: E402
from vertiplan.models.stages import encode_patches, train_stage  # noqa: E402
from vertiplan.models.train import count_parameters, data_fingerprint  # noqa: E402

# The paper's Table I and ablations (VertiCoder, Nazeri et al.), shown beside our numbers.
PAPER_TABLE1 = [
    {
        "model": "E2E ResNet-18",
        "learnable_M": 11.47,
        "total_M": 11.47,
        "fkd_train": 0.002,
        "fkd_test": 0.031,
        "ikd_train": 0.012,
        "ikd_test": 0.048,
        "bc_train": 0.015,
        "bc_test": 0.259,
        "pr_test_psnr": 18.91,
    },
    {
        "model": "VertiCoder frozen",
        "learnable_M": 0.01,
        "total_M": 2.71,
        "fkd_train": 0.007,
        "fkd_test": 0.009,
        "ikd_train": 0.073,
        "ikd_test": 0.045,
        "bc_train": 0.172,
        "bc_test": 0.159,
        "pr_test_psnr": 25.65,
    },
    {
        "model": "VertiCoder fine-tuned",
        "learnable_M": 0.88,
        "total_M": 2.71,
        "fkd_train": 0.003,
        "fkd_test": 0.002,
        "ikd_train": 0.008,
        "ikd_test": 0.002,
        "bc_train": 0.032,
        "bc_test": 0.017,
        "pr_test_psnr": 28.09,
    },
]
PAPER_ABLATIONS = {
    "mask 75%": (0.058, 0.050, 22.78),
    "mask 90%": (0.006, 0.055, 16.62),
    "sequential": (0.058, 0.050, 22.78),
    "interleaved": (0.065, 0.052, 22.31),
}

# Tiny architectures for --quick (the script is tested, not the numbers).
_Q_SWAE = '{"latent_dim": 32, "channels": [8, 8, 16, 16, 32]}'
_Q_VC = '{"d_model": 32, "n_heads": 2, "d_ff": 64, "n_layers": 1}'

# run name -> (stage, options). Options are `vertiplan train` options; "{runs}" is replaced by the
# runs folder. The shipped-weights script models/weights/TRAIN.sh trains a subset with the SAME
# options, so those runs are reused here.
_FROZEN = {"epochs": 10, "backbone": "{runs}/vc/model", "cache_dir": "{runs}/ctx_cache"}
FULL_RUNS: dict[str, tuple[str, dict[str, Any]]] = {
    "swae": ("swae", {"epochs": 3, "batch_size": 64}),
    "vc": ("verticoder", {"epochs": 3, "batch_size": 64, "swae": "{runs}/swae/model"}),
    **{f"{h}_frozen": (h, dict(_FROZEN)) for h in ("fkd", "ikd", "bc", "pr")},
    # fine-tuning starts from the frozen-trained head (linear probe, then fine-tune)
    "fkd_finetune": (
        "fkd",
        {
            "epochs": 4,
            "lr": 3e-4,
            "backbone": "{runs}/vc/model",
            "finetune": True,
            "init": "{runs}/fkd_frozen/model",
        },
    ),
    "e2e_fkd": ("e2e", {"epochs": 4, "task": "fkd"}),
    "tal": ("tal", {"epochs": 10}),
    "wmvct": ("wmvct", {"epochs": 10}),
    # the rest is benchmark-only: the other fine-tuned heads and E2E baselines with the same budget as
    # their FKD counterparts above; the pretext ablations compare three short pretexts of EQUAL budget
    # (150 steps of 64 windows, sized for a shared 2-core CPU), with frozen heads on 6000 windows.
    **{
        f"{h}_finetune": (
            h,
            {
                "epochs": 4,
                "lr": 3e-4,
                "backbone": "{runs}/vc/model",
                "finetune": True,
                "init": f"{{runs}}/{h}_frozen/model",
            },
        )
        for h in ("ikd", "bc", "pr")
    },
    **{f"e2e_{t}": ("e2e", {"epochs": 4, "task": t}) for t in ("ikd", "bc", "pr")},
    **{
        f"vc_abl_{v}": (
            "verticoder",
            {"epochs": 1, "batch_size": 64, "max_steps": 150, "swae": "{runs}/swae/model", **o},
        )
        for v, o in (
            ("mask75_seq", {}),
            ("mask90", {"mask_ratio": 0.9}),
            ("interleaved", {"ordering": "interleaved"}),
        )
    },
    **{
        f"{h}_abl_{v}": (h, {**_FROZEN, "backbone": f"{{runs}}/vc_abl_{v}/model", "max_windows": 6000})
        for v in ("mask75_seq", "mask90", "interleaved")
        for h in ("fkd", "pr")
    },
}
"""Run name -> (stage, ``vertiplan train`` options). The first ten are the shipped defaults
(models/weights/TRAIN.sh runs exactly these, with the same options, so the benchmark reuses them)."""


def quick_runs() -> dict[str, tuple[str, dict[str, Any]]]:
    """FULL_RUNS with tiny models and a handful of steps."""
    runs = {}
    for name, (stage, opt) in FULL_RUNS.items():
        o = dict(opt, epochs=1, max_steps=3)
        if stage == "swae":
            o.update(arch=_Q_SWAE, batch_size=32)
        elif stage == "verticoder":
            o.update(arch=_Q_VC, batch_size=16)
        elif stage == "e2e":
            o.update(width=4, batch_size=16)
        else:
            o.update(batch_size=16)
        runs[name] = (stage, o)
    return runs


def _resolve(opt: dict[str, Any], runs_dir: Path) -> dict[str, Any]:
    return {k: (v.replace("{runs}", str(runs_dir)) if isinstance(v, str) else v) for k, v in opt.items()}


def tiny_dataset(root: Path, seed: int) -> Path:
    """A tiny simulated dataset (about 40 s of driving) for --quick."""
    from vertiplan.data.collect import collect

    collect(
        root,
        minutes_rock=0.45,
        minutes_flat=0.25,
        episode_seconds=7.0,
        workers=1,
        seed=seed,
        test_fraction=0.25,
        progress=False,
    )
    return root


def run(
    data: Path,
    runs_dir: Path,
    out_dir: Path | None,
    quick: bool,
    seed: int = 0,
    threads: int | None = None,
    n_eval: int = 4000,
    n_starts: int = 150,
    only: list[str] | None = None,
) -> dict[str, Any]:
    from vertiplan.data import WindowDataset

    if threads:
        torch.set_num_threads(threads)
    t_all = time.perf_counter()
    runs = quick_runs() if quick else FULL_RUNS
    if quick:
        n_eval, n_starts = 256, 4
    if only and sorted(set(only) - set(runs)):
        raise ValueError(f"unknown runs {sorted(set(only) - set(runs))}; known: {sorted(runs)}")
    try:
        train_ds = WindowDataset(data, "train", cache="disk")
        test_ds = WindowDataset(data, "test", cache="disk")
    except OSError:
        train_ds, test_ds = WindowDataset(data, "train"), WindowDataset(data, "test")
    dhash = data_fingerprint(data)
    t0 = time.perf_counter()
    train_cache = build_window_cache(train_ds, progress=not quick)
    test_cache = build_window_cache(test_ds, progress=not quick)
    t_cache = time.perf_counter() - t0
    models, train_seconds = _train_runs(runs, only, train_ds, train_cache, runs_dir, seed, dhash)
    if only:  # training lanes only; a later run without --only evaluates everything
        return {"trained": sorted(models), "train_seconds": train_seconds}

    # evaluation data: windows with precomputed latents for VertiCoder models (same numbers, faster)
    sub_train = train_cache.subset(_pick(len(train_cache), n_eval, seed))
    sub_test = test_cache.subset(_pick(len(test_cache), n_eval, seed + 1))
    scores = _Scores(models, sub_train, sub_test, train_ds.stats["delta_scale"])
    t0 = time.perf_counter()
    table = _table1(models, scores, quick)
    ablations = _ablations(scores)
    t_eval = time.perf_counter() - t0
    t0 = time.perf_counter()
    multistep, n_starts_used, n_episodes = _multistep(
        models, test_ds, train_ds.meta.get("robot"), n_starts, seed
    )
    t_multi = time.perf_counter() - t0

    meta = {
        "data": str(data),
        "data_hash": dhash,
        "train_windows": len(train_cache),
        "test_windows": len(test_cache),
        "eval_windows": {"train": len(sub_train), "test": len(sub_test)},
        "quick": quick,
        "seed": seed,
        "runs_dir": str(runs_dir),
        "runs": {k: [s, _resolve(o, runs_dir)] for k, (s, o) in runs.items()},
        "train_seconds": train_seconds,
        "cache_seconds": round(t_cache, 1),
        "eval_seconds": round(t_eval, 1),
        "multistep_seconds": round(t_multi, 1),
        "total_seconds": round(time.perf_counter() - t_all, 1),
        "torch_threads": torch.get_num_threads(),
    }
    paths = _write(table, ablations, multistep, meta, out_dir, n_starts_used, n_episodes)
    return {"table1": table, "ablations": ablations, "multistep": multistep, "meta": meta, "paths": paths}


def _train_runs(
    runs: dict[str, Any],
    only: list[str] | None,
    train_ds: Any,
    train_cache: Any,
    runs_dir: Path,
    seed: int,
    dhash: str,
) -> tuple[dict[str, torch.nn.Module], dict[str, float]]:
    """Train (or reuse) every run; returns name -> module (eval mode) and name -> training seconds."""
    maps = episode_maps(train_ds)
    models: dict[str, torch.nn.Module] = {}
    train_seconds: dict[str, float] = {}
    for name, (stage, opt) in runs.items():
        if only and name not in only:
            continue
        o = _resolve(opt, runs_dir)
        options = TrainOptions.from_dict({"seed": seed, "progress": False, "device": "cpu", **o})
        res = train_stage(
            stage,
            options,
            train_cache,
            runs_dir / name,
            stats=train_ds.stats,
            maps=maps,
            data_hash=dhash,
            robot=train_ds.meta.get("robot"),
        )
        models[name] = res.module.eval()
        # the run's own training time (summed epochs from its log), also when reused from an earlier run
        train_seconds[name] = round(sum(h.get("seconds", 0.0) for h in res.history), 1)
        print(f"[bench] {name}: {res.steps} steps, {res.seconds:.1f} s", file=sys.stderr, flush=True)
    return models, train_seconds


class _Scores:
    """``scores(name, task) -> (train MSE, test MSE)`` of a trained run on the evaluation windows."""

    def __init__(
        self, models: dict[str, torch.nn.Module], sub_train: Any, sub_test: Any, ds_scale: Any
    ) -> None:
        self.models, self.sub, self.ds_scale = models, (sub_train, sub_test), ds_scale
        self.latent_sets: dict[str, tuple[CachedWindows, CachedWindows]] = {}

    def eval_sets(self, model: torch.nn.Module) -> tuple[Any, Any]:
        if isinstance(model, HeadModel):
            swae = model.backbone.swae
            key = _weights_key(swae)  # every head copies the same frozen SWAE: encode once
            if key not in self.latent_sets:
                self.latent_sets[key] = tuple(
                    CachedWindows(c, latents=encode_patches(swae, c.patches, progress=False), next_patch=True)
                    for c in self.sub
                )
            return self.latent_sets[key]
        return tuple(CachedWindows(c, with_patches=True) for c in self.sub)

    def __call__(self, name: str, task: str) -> tuple[float, float]:
        m = self.models[name]
        tr, te = self.eval_sets(m)
        return task_mse(m, tr, task, self.ds_scale), task_mse(m, te, task, self.ds_scale)


def _table1(models: dict[str, torch.nn.Module], scores: _Scores, quick: bool) -> list[dict[str, Any]]:
    table = []
    for label, prefix in (
        ("E2E-18 (slim, width 16)" if not quick else "E2E-18 (tiny)", "e2e_{}"),
        ("VertiCoder frozen", "{}_frozen"),
        ("VertiCoder fine-tuned", "{}_finetune"),
    ):
        row: dict[str, Any] = {"source": "vertiplan sim", "model": label}
        learn, total = count_parameters(models[prefix.format("fkd")])
        row["learnable_M"], row["total_M"] = round(learn / 1e6, 3), round(total / 1e6, 3)
        for task in ("fkd", "ikd", "bc"):
            row[f"{task}_train"], row[f"{task}_test"] = scores(prefix.format(task), task)
        row["pr_test_psnr"] = psnr(scores(prefix.format("pr"), "pr")[1])
        table.append(row)
    return table + [{"source": "paper (real robot)", **r} for r in PAPER_TABLE1]


def _ablations(scores: _Scores) -> list[dict[str, Any]]:
    ablations = []
    for label, v in (
        ("mask 75%", "mask75_seq"),
        ("mask 90%", "mask90"),
        ("sequential", "mask75_seq"),
        ("interleaved", "interleaved"),
    ):
        ftr, fte = scores(f"fkd_abl_{v}", "fkd")
        p = PAPER_ABLATIONS[label]
        ablations.append(
            {
                "variant": label,
                "fkd_train": ftr,
                "fkd_test": fte,
                "pr_test_psnr": psnr(scores(f"pr_abl_{v}", "pr")[1]),
                "paper_fkd_train": p[0],
                "paper_fkd_test": p[1],
                "paper_pr_test_psnr": p[2],
            }
        )
    return ablations


def _multistep(
    models: dict[str, torch.nn.Module], test_ds: Any, robot: Any, n_starts: int, seed: int
) -> tuple[list[dict[str, Any]], int, int]:
    """Multi-step accuracy on held-out episodes: rows, number of start states, number of episodes."""
    from vertiplan.models.kinematic import KinematicDynamics
    from vertiplan.types import RobotSpec

    episodes = episodes_of(test_ds)
    horizons = (1, 5, 10, 20)
    starts = start_points(episodes, max(horizons), n_starts, seed=seed)
    rock = {i for i, ep in enumerate(episodes) if ep.kind == "rock"}
    rock_starts = [s for s in starts if s[0] in rock]
    forward = {
        "VertiCoder FKD (frozen)": models["fkd_frozen"].dynamics(),
        "VertiCoder FKD (fine-tuned)": models["fkd_finetune"].dynamics(),
        "E2E-18 FKD": models["e2e_fkd"].dynamics(),
        "TAL": models["tal"].dynamics(),
        "WM-VCT": models["wmvct"].dynamics(),
        "kinematic": KinematicDynamics(RobotSpec.from_dict(robot) if robot else RobotSpec.v4w()),
        "constant velocity": ConstantVelocity(),
    }
    multistep = []
    for label, dyn in forward.items():
        t1 = time.perf_counter()
        err = multistep_errors(dyn, episodes, starts, horizons)
        row = {"model": label}
        for h in horizons:
            row[f"pos_{h}_m"] = err["pos_m"][h]
        for h in horizons:
            row[f"rot_{h}_deg"] = err["rot_deg"][h]
        row["n_starts"] = err["n"]
        if rock_starts:  # the same starts, rock-testbed episodes only (flat ground is the easy part)
            er = multistep_errors(dyn, episodes, rock_starts, (10,))
            row["pos_10_m_rock"], row["rot_10_deg_rock"], row["n_rock"] = (
                er["pos_m"][10],
                er["rot_deg"][10],
                er["n"],
            )
        row["rollout_s"] = round(time.perf_counter() - t1, 2)
        multistep.append(row)
    return multistep, len(starts), len(episodes)


def _write(
    table: list,
    ablations: list,
    multistep: list,
    meta: dict,
    out_dir: Path | None,
    n_starts: int,
    n_episodes: int,
) -> dict[str, Any]:
    notes = _notes(meta)
    paths = {}
    paths["table1"] = write_results(
        "models_table1",
        table,
        "Table I on simulated data (MSE on normalised targets; PR in dB)",
        _plot_table1,
        meta=meta,
        notes=notes,
        out_dir=out_dir,
    )
    paths["ablations"] = write_results(
        "models_ablations",
        ablations,
        "Pretext ablations (frozen heads)",
        _plot_ablations,
        meta=meta,
        notes=notes,
        out_dir=out_dir,
    )
    paths["multistep"] = write_results(
        "models_multistep",
        multistep,
        "Multi-step FKD error on held-out episodes (recorded actions)",
        _plot_multistep,
        meta=meta,
        notes=notes + f"\n\n{n_starts} start states on {n_episodes} held-out "
        "episodes; pos = 3-D position error (m), rot = angle of the relative rotation (deg), "
        "mean over starts.",
        out_dir=out_dir,
    )
    return paths


def _weights_key(module: torch.nn.Module) -> str:
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _pick(n: int, k: int, seed: int) -> list[int]:
    import numpy as np

    if n <= k:
        return list(range(n))
    return sorted(np.random.default_rng(seed).choice(n, size=k, replace=False).tolist())


def _notes(meta: dict[str, Any]) -> str:
    return (
        f"Data {meta['data']} ({meta['train_windows']} train / {meta['test_windows']} test windows; test ="
        f" held-out terrains); metrics on {meta['eval_windows']['train']} train / "
        f"{meta['eval_windows']['test']} test windows. Models trained by this script with the library's "
        f"stages in {meta['runs_dir']}, CPU-sized epochs (the paper trains 300 + 50 epochs on a GPU). "
        f"{'QUICK MODE: tiny data and tiny models, numbers are meaningless. ' if meta['quick'] else ''}"
        f"Total {meta['total_seconds']} s."
    )


def _plot_table1(ax: Any, rows: list[dict[str, Any]]) -> None:
    import numpy as np

    ours = [r for r in rows if r["source"] == "vertiplan sim"]
    tasks = ["fkd_test", "ikd_test", "bc_test"]
    x = np.arange(len(tasks))
    w = 0.8 / max(len(ours), 1)
    for i, r in enumerate(ours):
        ax.bar(x + i * w, [max(r[t], 1e-6) for t in tasks], w, label=r["model"])
    ax.set_xticks(x + w * (len(ours) - 1) / 2, [t.replace("_", " ") for t in tasks])
    ax.set_yscale("log")
    ax.set_ylabel("test MSE (normalised)")
    ax.legend(fontsize=8)


def _plot_ablations(ax: Any, rows: list[dict[str, Any]]) -> None:
    ax.bar([r["variant"] for r in rows], [r["fkd_test"] for r in rows], color="tab:blue")
    ax.set_ylabel("FKD test MSE (normalised)")
    ax2 = ax.twinx()
    ax2.plot([r["variant"] for r in rows], [r["pr_test_psnr"] for r in rows], "o-", color="tab:red")
    ax2.set_ylabel("PR test PSNR (dB)", color="tab:red")


def _plot_multistep(ax: Any, rows: list[dict[str, Any]]) -> None:
    hs = sorted(int(k.split("_")[1]) for k in rows[0] if k.startswith("pos_"))
    for r in rows:
        ax.plot(hs, [max(r[f"pos_{h}_m"], 1e-5) for h in hs], "o-", label=r["model"])
    ax.set_xlabel("autoregressive steps (0.1 s each)")
    ax.set_ylabel("mean position error (m)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny collect + tiny models (tests the script)")
    p.add_argument("--data", type=Path, help="dataset folder (default with --quick: a tiny fresh collect)")
    p.add_argument("--runs", type=Path, help="training runs folder (reused / resumed)")
    p.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--n-eval", type=int, default=4000, help="windows per split for the MSE columns")
    p.add_argument("--n-starts", type=int, default=150, help="start states for the multi-step errors")
    p.add_argument(
        "--only", nargs="+", help="only train these runs (no evaluation), e.g. to run lanes in parallel"
    )
    p.add_argument(
        "--sections",
        nargs="+",
        choices=("paper", "ranking"),
        default=["paper"],
        help="paper: Table I, ablations, multi-step errors (trains the models); ranking: how the shipped "
        "models rank MPPI's samples vs MuJoCo on a held-out branched dataset (benchmarks/ranking.py)",
    )
    p.add_argument("--branched", type=Path, nargs="+", help="ranking: held-out branched dataset folder(s)")
    p.add_argument("--ranking-models", nargs="+", help="ranking: models (default: all shipped + kinematic)")
    p.add_argument("--max-states", type=int, help="ranking: at most this many states (a seeded subset)")
    a = p.parse_args(argv)
    if "ranking" in a.sections:
        from benchmarks.ranking import MODELS, run_ranking

        if not a.branched:
            p.error(
                "--sections ranking needs --branched DATASET (vertiplan collect --branched --split heldout)"
            )
        if a.threads:
            torch.set_num_threads(a.threads)
        try:
            r = run_ranking(
                a.branched, a.ranking_models or MODELS, out_dir=a.out, max_states=a.max_states, seed=a.seed
            )
        except ValueError as e:  # bad input (a dataset of another simulator version, a model missing)
            print(f"models.py: error: {e}", file=sys.stderr)
            return 2
        print(f"ranking: {r['paths']['md']}")
        if a.sections == ["ranking"]:
            return 0
    with tempfile.TemporaryDirectory() as tmp:
        data = a.data
        if data is None:
            if not a.quick:
                p.error("--data is required without --quick")
            data = tiny_dataset(Path(tmp) / "data", seed=1000 + a.seed)
        runs = a.runs or (Path(tmp) / "runs" if a.quick else Path("runs") / "models_bench")
        res = run(data, runs, a.out, a.quick, a.seed, a.threads, a.n_eval, a.n_starts, a.only)
    for k, path in res.get("paths", {}).items():
        print(f"{k}: {path['md']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
