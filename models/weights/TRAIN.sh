#!/usr/bin/env bash
# Reproduces the shipped default weights in models/weights/ with vertiplan's own commands.
#
#   DATA=data/sim_v1 RUNS=runs/sim_v1 bash models/weights/TRAIN.sh
#
# 1. collects the simulated dataset if $DATA does not exist (30 simulated minutes, seed 0);
# 2. trains, in two parallel lanes of one torch thread each (sized for a shared 2-core CPU):
#    lane A: SWAE -> VertiCoder pretext -> frozen FKD/IKD/BC/PR heads -> fine-tuned FKD
#    lane B: E2E-18-slim FKD, TAL, WM-VCT
# 3. exports them (fp16) into models/weights/ (vertiplan train export);
# 4. trains the latent rollout on the exported VertiCoder and exports it too (verticoder-latent).
# Every run is resumable: rerun the script after a kill and it continues where it stopped.
# --amp is pinned to what `--amp auto` chose (by timing) for the shipped runs, so that a rerun does
# the same arithmetic whatever the machine's load (auto may pick differently elsewhere).
# Shipped run (2026-12-13, 2 shared x86-64 cores, 1 torch thread per lane): lane A 2214 s
# (swae 554, vc 555, heads 143/103/64/108, fine-tuned FKD 687), lane B 586 s (e2e 441, tal 89,
# wmvct 56); about 37 min in all.
# The options are those of the first ten runs of benchmarks/models.py (FULL_RUNS), so the benchmark
# with --runs $RUNS reuses these runs. Logs: $LOGS/train_<run>.log, with wall times.
set -euo pipefail
cd "$(dirname "$0")/../.."
VP=${VP:-.venv/bin/vertiplan}
DATA=${DATA:-data/sim_v1}
RUNS=${RUNS:-runs/sim_v1}
LOGS=${LOGS:-$RUNS/logs}
SEED=${SEED:-0}
mkdir -p "$RUNS" "$LOGS"

if [ ! -f "$DATA/meta.json" ]; then
  $VP collect --out "$DATA" --minutes-rock 20 --minutes-flat 10 --workers 2 --seed 0
fi

COMMON="--data $DATA --seed $SEED --threads 1 --no-progress"

train() {  # train RUN STAGE [options...]
  local run=$1; shift
  local t0=$SECONDS
  echo "[$(date -u +%H:%M:%S)] start $run: vertiplan train $* $COMMON --out $RUNS/$run" >> "$LOGS/train_$run.log"
  nice -n 5 $VP train "$@" $COMMON --out "$RUNS/$run" >> "$LOGS/train_$run.log" 2>&1
  echo "[$(date -u +%H:%M:%S)] done $run in $((SECONDS - t0)) s" | tee -a "$LOGS/train_$run.log"
}

lane_a() {
  train swae swae --epochs 3 --batch-size 64 --amp off
  train vc verticoder --epochs 3 --batch-size 64 --swae "$RUNS/swae/model" --amp bf16
  for h in fkd ikd bc; do
    train "${h}_frozen" "$h" --epochs 10 --backbone "$RUNS/vc/model" --cache-dir "$RUNS/ctx_cache" --amp off
  done
  train pr_frozen pr --epochs 10 --backbone "$RUNS/vc/model" --cache-dir "$RUNS/ctx_cache" --amp bf16
  train fkd_finetune fkd --epochs 4 --lr 3e-4 --backbone "$RUNS/vc/model" --finetune \
    --init "$RUNS/fkd_frozen/model" --amp off
}

lane_b() {
  train e2e_fkd e2e --epochs 4 --task fkd --amp off
  train tal tal --epochs 10 --amp off
  train wmvct wmvct --epochs 10 --amp off
}

T0=$SECONDS
lane_a &
A=$!
lane_b &
B=$!
wait $A
wait $B
echo "[$(date -u +%H:%M:%S)] all runs done in $((SECONDS - T0)) s"

# the FKD model that ships as "verticoder" (FKD=fkd_frozen to ship the frozen one)
$VP train export --runs "$RUNS" --weights models/weights --fkd "${FKD:-fkd_finetune}"

# 4. the latent rollout ("verticoder-latent"): a GRU cell on the ctx of the SHIPPED (fp16) fine-tuned
# backbone, trained on the 20-step unrolled pose error with that backbone frozen; it is only valid on
# the backbone whose ctx it learnt (its JSON names models/weights/verticoder and its sha256), so it
# trains after the export. Shipped run (2026-12-16, one torch thread on a 2-core CPU shared by ~6
# jobs, load 6-15): 1,717 s in all (ctx of the 16,642 windows 105 s, then 15 epochs).
train latent_h20 verticoder-latent --epochs 15 --horizon 20 --backbone models/weights/verticoder
$PY -c "from vertiplan.models.verticoder_latent_train import export_latent as e; \
e('$RUNS/latent_h20/model', 'models/weights/verticoder-latent', 'models/weights/verticoder')"
