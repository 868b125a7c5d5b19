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
# 4. trains the latent rollout on the exported VertiCoder and exports it too (verticoder-latent);
# 5. fine-tunes the IKD head with its backbone from the exported frozen head and pretext backbone, and
#    exports it as the default IKD (verticoder_ikd; the frozen one stays as verticoder_ikd_frozen);
# 6. fine-tunes the shipped TAL / WM-VCT / E2E on the multi-step (unrolled) loss (--horizon) into
#    extra weights loadable by their own names (tal-ms, ...), next to the 1-step defaults.
# 7. fine-tunes the shipped VertiCoder backbone together with the shipped latent cell on the same
#    20-step loss into the extra weight verticoder-latent-ft (its own backbone + cell, no SWAE).
# Options not given here take the stage's recipe defaults (vertiplan.models.recipes.STAGES).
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
PY=${PY:-.venv/bin/python}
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
  train e2e_bc e2e --epochs 4 --task bc --amp off  # the e2e-bc policy (shipped run: 200 s, 2026-12-16)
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

# 5. the fine-tuned IKD ("ikd", the default of the ompl-ikd tracker): backbone + IKD head fine-tuned
# together (as the fine-tuned FKD), starting from the SHIPPED (fp16) frozen IKD head and the pretext
# backbone it sits on (the run refuses a head trained on another backbone). Its export holds its own
# fine-tuned backbone and head without the frozen SWAE (taken from models/weights/swae by hash):
# 1.7 MB. (Its own run name: benchmarks/models.py's ikd_finetune starts from the fp32 runs instead.)
# Shipped run (2026-12-16, one torch thread on the shared 2-core CPU, load 2-5): 4 epochs.
train ikd_ft_shipped ikd --epochs 4 --lr 3e-4 --finetune --backbone models/weights/verticoder_pretext \
  --init models/weights/verticoder_ikd_frozen --amp off
$PY -c "from vertiplan.models.export import export_finetuned_head as e; \
e('$RUNS/ikd_ft_shipped/model', 'models/weights/verticoder_ikd')"

# 6. multi-step variants, fine-tuned from the SHIPPED 1-step weights on the N-step unrolled loss
# (vertiplan.models.multistep_train) and shipped as extra weights loadable by their own names
# (vp.models.load_default("tal-ms")); the 1-step defaults stay. Shipped runs (2026-12-16, one torch
# thread on the shared 2-core CPU, load 2-5): tal-ms 494 s, wmvct-ms 440 s, e2e-ms 706 s (E2E on a
# 10-step loss: its ResNet per step costs ~5x TAL's).
train tal_h20 tal --horizon 20 --init models/weights/tal --epochs 3 --batch-size 64 --lr 3e-4 --amp off
$PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/tal_h20/model', 'models/weights/tal-ms')"
train wmvct_h20 wmvct --horizon 20 --init models/weights/wmvct --epochs 3 --batch-size 64 --lr 3e-4 --amp off
$PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/wmvct_h20/model', 'models/weights/wmvct-ms')"
train e2e_h10 e2e --task fkd --horizon 10 --init models/weights/e2e --epochs 2 --batch-size 32 --lr 3e-4 --amp off
$PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/e2e_h10/model', 'models/weights/e2e-ms')"

# 7. the latent rollout with its backbone FINE-TUNED ("verticoder-latent-ft"): the shipped backbone
# (models/weights/verticoder: transformer, tokens, input projections; its SWAE stays frozen, latents
# computed once per distinct patch) and the shipped latent cell trained together on the same 20-step
# unrolled loss, the backbone at 0.3x the cell's learning rate (1e-3). --init must be a cell trained on
# this very backbone (sha256, else the run refuses). Its export holds its own fine-tuned backbone and
# cell without the SWAE (taken from models/weights/swae by sha256); the default verticoder-latent
# weights stay as they are. Shipped run (2026-12-16, one torch thread on the shared 2-core CPU, load
# 3-7): 1,796 s in all (window cache + SWAE latents 20 s, then 10 epochs of 125-305 s as the load rose).
train latent_ft_h20 verticoder-latent --finetune --epochs 10 --horizon 20 --lr 1e-3 \
  --backbone models/weights/verticoder --init models/weights/verticoder-latent
$PY -c "from vertiplan.models.verticoder_latent_train import export_latent_ft as e; \
e('$RUNS/latent_ft_h20/model', 'models/weights/verticoder-latent-ft', 'models/weights/swae')"

# 8. the BC policies (verticoder_bc, e2e_bc; issue 22): trained on planner DEMONSTRATIONS, not on the
# teleop data (which wobbles towards random targets: both BC pipelines were 0/10 on the deployment
# benchmark, benchmarks/bc.py). kinematic-mppi (the cheap demonstrator: ~12 ms a step on this CPU; the
# oracle and the learned pipelines are 10-100x slower) crosses training rock testbeds (seeds 500000+,
# disjoint from the suite, the deployment testbeds and the teleop data), successes only; then one
# DAgger round: the demo-trained VertiCoder BC head drives (the demonstrator's action executed with
# probability 0.3) and kinematic-mppi labels every state it visits. Both heads train on the union.
# The demonstrator plans with the default (v2) costs; demonstration seed 6 (terrains 560000+).
# Shipped run (2026-12-25 later, 2 shared cores, one torch thread, load 1-8): demos 20.0 simulated min
# (335 of 343 crossings kept) in 172 CPU s; DAgger 5 min (92 episodes, 74 goal) in 66 CPU s; frozen BC
# head 10 epochs 201 s wall, then 20 epochs on the union; E2E BC 4 epochs; see docs/deployment.md.
# (The weights shipped before them: the same recipe with seed 0 and the demonstrator on the v1 costs:
# verticoder-bc 7/10, e2e-bc 9/10; benchmarks/results/bc_pipelines_demos_v1.*.)
DEMOS=${DEMOS:-data/demos_v2}
DAGGER=${DAGGER:-data/dagger_v2}
BCDATA=${BCDATA:-data/bc_v2}
BC_SEED=${BC_SEED:-6}
$VP collect --policy kinematic-mppi --successes-only --minutes-rock 20 --episode-seconds 20 --seed $BC_SEED \
  --out "$DEMOS" --no-progress
COMMON="--data $DEMOS --seed $SEED --threads 1 --no-progress"
train bc_demo bc --epochs 10 --backbone models/weights/verticoder_pretext \
  --cache-dir "$RUNS/ctx_cache" --amp off
$VP collect --policy kinematic-mppi --dagger-bc "verticoder-bc=$RUNS/bc_demo/model" --beta 0.3 \
  --minutes-rock 5 --episode-seconds 20 --seed $BC_SEED --out "$DAGGER" --no-progress
[ -f "$BCDATA/meta.json" ] || $PY -c "from vertiplan.demonstrations import merge_datasets as m; \
m('$BCDATA', ['$DEMOS', '$DAGGER'])"
COMMON="--data $BCDATA --seed $SEED --threads 1 --no-progress"
train bc_dagger1 bc --epochs 20 --backbone models/weights/verticoder_pretext --cache-dir "$RUNS/ctx_cache" --amp off
train e2e_bc_dagger1 e2e --task bc --epochs 4 --amp off
$PY -c "from vertiplan.models.export import save_head_only as s; from vertiplan.models.registry import load_trained as l; \
from pathlib import Path; s('models/weights/verticoder_bc', l('$RUNS/bc_dagger1/model'), 'verticoder_pretext', Path('models/weights'), dtype='fp16')"
$PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/e2e_bc_dagger1/model', 'models/weights/e2e_bc')"

# 8b. two further DAgger rounds and a fine-tuned head (issue 22; 2026-12-25, branch i22, after the merge
# of main's costs v2: the kinematic-mppi demonstrator now labels with the v2 set, the demos and round 1
# above were labelled with v1). NOT SHIPPED: on the 10 deployment testbeds every candidate was worse than
# the round-1 weights above (verticoder-bc 7/10): round 2 6/10, round 3 5/10, fine-tuned head 3/10;
# docs/deployment.md. Recorded so the rounds can be reproduced. Each round: the previous round's frozen
# BC head drives, kinematic-mppi labels every visited state; seed k puts round k's terrains at
# 500000 + 10000 k + 5000 + j (disjoint from the demos, the other rounds, the suite and the deployment).
# Shipped-run machine: 2 shared cores, one torch thread, load 4-8.
#   round 2: 5.0 simulated min, 93 episodes (72 goal), 62 CPU s (213 s wall)
#   round 3: 5.0 simulated min, 94 episodes (64 goal), 71 CPU s (126 s wall)
#   frozen BC head, 20 epochs: 101 CPU s (round 2, 16,268 samples), 133 CPU s (round 3, 18,964)
#   E2E BC, 4 epochs: 72 CPU s (round 2), 91 CPU s (round 3)
#   fine-tuned BC head (backbone + head from the round-3 frozen head, lr 3e-4, 3 epochs): 486 CPU s
if [ -n "${BC_MORE_ROUNDS:-}" ]; then  # on the seed-0 (v1-era) folders of the earlier step 8
  DEMOS=data/demos_v1; DAGGER=data/dagger_v1; BCDATA=data/bc_v1
  PREV=bc_dagger1
  for K in 2 3; do
    BETA=$([ $K = 2 ] && echo 0.2 || echo 0.1)
    $VP collect --policy kinematic-mppi --dagger-bc "verticoder-bc=$RUNS/$PREV/model" --beta $BETA \
      --minutes-rock 5 --episode-seconds 20 --seed $K --out "${DAGGER%_v1}${K}_v1" --no-progress
    SRCS="'$DEMOS', '$DAGGER'"; for I in $(seq 2 $K); do SRCS="$SRCS, '${DAGGER%_v1}${I}_v1'"; done
    [ -f "${BCDATA}_r$K/meta.json" ] || $PY -c "from vertiplan.demonstrations import merge_datasets as m; \
m('${BCDATA}_r$K', [$SRCS])"
    COMMON="--data ${BCDATA}_r$K --seed $SEED --threads 1 --no-progress"
    train bc_dagger$K bc --epochs 20 --backbone models/weights/verticoder_pretext --cache-dir "$RUNS/ctx_cache" --amp off
    train e2e_bc_dagger$K e2e --task bc --epochs 4 --amp off
    PREV=bc_dagger$K
  done
  train bc_ft3 bc --finetune --epochs 3 --lr 3e-4 --backbone models/weights/verticoder_pretext \
    --init "$RUNS/bc_dagger3/model" --amp off
  # candidates on the deployment testbeds (run checkpoints, fp32):
  for K in 2 3; do $PY benchmarks/bc.py --pipelines verticoder-bc,e2e-bc --name bc_deploy_cand_r$K \
    --verticoder-bc-weights "$RUNS/bc_dagger$K/model" --e2e-bc-weights "$RUNS/e2e_bc_dagger$K/model"; done
  $PY benchmarks/bc.py --pipelines verticoder-bc --name bc_deploy_cand_ft3 --verticoder-bc-weights "$RUNS/bc_ft3/model"
fi

# 9. round 1 of data where the planners drive (issues 21 and 19): the teleop data above avoids slopes (its
# targets prefer low ground and a careful driver steers around tilted terrain), so every learned model
# predicted that a 40 deg ramp stops the robot (latent VertiCoder 1.2 m where MuJoCo drives 2.7 m, TAL
# pitch 67 deg where it is 41) and the learned MPPI rows passed no slope task. Round 1 adds, on TRAINING
# terrains only: 10 min of teleop on seeded slope courses (ramps up and down, side slopes; generator
# slope_course, collect seed 7), 10 min of kinematic-mppi driving slope courses end to end (failures kept;
# demonstration seeds 540000+) and 6 min of kinematic-mppi crossing rock testbeds (seeds 550000+), merged
# with the teleop data ($DATA). The latent cell (on the shipped backbone, frozen), TAL and WM-VCT retrain on
# the merged data with the same recipe options as above but for the latent cell's 10 epochs (15 before);
# the VertiCoder backbone, its heads, E2E and the *-ms / -ft extras keep their round-0 weights.
# Shipped run (2026-12-25, 2 shared cores, one torch thread per run, load 6-16): collection 1,474 s
# (teleop, wall) + 341 s (slopes teleop) + 1,347 s (slope courses, 119 CPU s) + 59 CPU s (rocks);
# latent 30,509 windows (ctx 224 s) x 10 epochs; TAL 278 s; WM-VCT 156 s.
planner_round() {  # planner_round TAG DATA: retrain and export the latent cell, TAL and WM-VCT on DATA
  local tag=$1
  COMMON="--data $2 --seed $SEED --threads 1 --no-progress"
  train "latent_$tag" verticoder-latent --epochs 10 --horizon 20 --backbone models/weights/verticoder
  train "tal_$tag" tal --epochs 10 --amp off
  train "wmvct_$tag" wmvct --epochs 10 --amp off
  $PY -c "from vertiplan.models.verticoder_latent_train import export_latent as e; \
e('$RUNS/latent_$tag/model', 'models/weights/verticoder-latent', 'models/weights/verticoder')"
  $PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/tal_$tag/model', 'models/weights/tal')"
  $PY -c "from vertiplan.models.export import export_checkpoint as e; e('$RUNS/wmvct_$tag/model', 'models/weights/wmvct')"
}
R1=${R1:-data/mix_r1}
if [ -n "${ROUND1:-1}" ]; then
  $VP collect --out data/slopes_v1 --minutes-rock 10 --minutes-flat 0 --rock-generator slope_course \
    --seed 7 --workers 2 --no-progress
  $VP collect --policy kinematic-mppi --rock-generator slope_course --minutes-rock 10 --episode-seconds 20 \
    --seed 4 --out data/onpolicy_slopes_r1 --no-progress
  $VP collect --policy kinematic-mppi --minutes-rock 6 --episode-seconds 20 --seed 5 \
    --out data/onpolicy_rocks_r1 --no-progress
  [ -f "$R1/meta.json" ] || $PY -c "from vertiplan.demonstrations import merge_datasets as m; \
m('$R1', ['$DATA', 'data/slopes_v1', 'data/onpolicy_slopes_r1', 'data/onpolicy_rocks_r1'])"
  planner_round r1 "$R1"
fi

# 10. round 2 (issue 21): the round-1 latent VertiCoder planner itself drives (verticoder-latent-mppi at
# the demonstrator budget K 256, H 20: vertiplan.demonstrations.DEMO_SETTINGS), on TRAINING terrains only:
# 8 min of slope courses (demonstration seed 8: terrains 580000+; 92 attempts, 81 reaching the goal,
# failures kept) and 6 min of rock testbeds (seed 9: 590000+; 103 attempts, all reaching the goal), merged
# with round 1's sources (38,141 windows). Same recipes and epochs as round 1; every learned model of
# round 1 retrains on the same data. Shipped run (2026-12-25, 2 shared cores, one torch thread per run,
# load ~4): collection 1,589 s + 1,244 s wall (591 + 458 CPU s); latent 483 s (ctx 94 s), TAL 113 s,
# WM-VCT 72 s. No exploration noise (--action-noise came later in the same session).
# Closed loop (45 certified tasks, v2, K32-H10; benchmarks/results/model_rounds_r2.*): latent 34 -> 32,
# TAL 28 -> 32, WM-VCT 32 -> 28 (none significant); the final round ships (the issue's rule).
R2=${R2:-data/mix_r2}
if [ -n "${ROUND2:-1}" ]; then
  $VP collect --policy verticoder-latent-mppi --rock-generator slope_course --minutes-rock 8 \
    --episode-seconds 20 --seed 8 --out data/onpolicy_slopes_r2 --no-progress
  $VP collect --policy verticoder-latent-mppi --minutes-rock 6 --episode-seconds 20 --seed 9 \
    --out data/onpolicy_rocks_r2 --no-progress
  [ -f "$R2/meta.json" ] || $PY -c "from vertiplan.demonstrations import merge_datasets as m; \
m('$R2', ['$DATA', 'data/slopes_v1', 'data/onpolicy_slopes_r1', 'data/onpolicy_rocks_r1', \
'data/onpolicy_slopes_r2', 'data/onpolicy_rocks_r2'])"
  planner_round r2 "$R2"
fi

# 11. round 3 (issue 21): branched rows. At 420 states that kinematic-mppi visited on TRAINING terrains
# (branched split "train", seeds 0-2), the K = 32 sequences its MPPI drew there were rolled out by MuJoCo
# over H 15 + C 10 steps (vertiplan.data.branched). Every such sample joins round 2's windows as a row of
# its own (models/unrolled.branched_futures; 13,440 rows): the sequences MPPI weighs against each other,
# with their exact outcome -- the within-state contrast that driving data never shows. The latent cell
# retrains from scratch with round 2's recipe plus --branched. The branched folders of seeds 0 and 1 were
# collected before costs v2 became kinematic-mppi's default, seed 2 after: a rerun today re-collects
# seeds 0-1 with the v2 planner, so their samples (not their physics) may differ.
# Shipped run (2026-12-25, 2 shared cores, one torch thread, load 3-5): latent 10 epochs, ~800 s wall
# (ctx reused from round 2's run folder; branched rows 17 s).
# Closed loop (45 certified tasks x episode seeds 0-2, v2, K32-H10; benchmarks/results/model_rounds_r3.*):
# latent 94 -> 102 of 135 (16 gained, 8 lost, p = 0.15; kinematic-mppi 94); ompl-latent 30 -> 34 of 45.
# ompl-latent over the same 3 seeds: 93 of 135 against ompl-kinematic-mppi's 101 (11 gained, 19 lost, p = 0.20;
# benchmarks/results/ompl_rounds_r3_seeds.*): seed 0's 34 vs 35 did not hold up.
# Confirmatory, declared before running (fresh episode seeds 5-14, 450 pairs; model_rounds_r3_confirm.*):
# latent r3 315, kinematic-mppi 321 (41:47, p = 0.59). On fresh held-out branched states (v2 planner, 110
# moving in rocks; ranking_within_state.*) r3 - kinematic: cost rho +0.03, top-8 +0.03, both within noise.
# Tried after round 3, NOT SHIPPED: the round-3 cell fine-tuned on the branched rows alone in batches of
# whole states (vertiplan.models.verticoder_latent_within.train_latent_within; 5 epochs, lr 3e-4, ~65 s):
# + the within-state relative error: +0.00 cost rho; + a pairwise max-tilt ranking loss: tilt rho -0.03;
# 20 epochs on those rows alone: cost rho -0.05 (forgets). Re-run (data as in round 3):
#   $PY -c "from vertiplan.models.verticoder_latent_within import train_latent_within as t; \
# t(['data/branched_train', 'data/branched_train_s1', 'data/branched_train_s2'], '$RUNS/within', \
# 'models/weights/verticoder-latent', 'models/weights/verticoder', within_weight=1.0, threads=1)"
# Ranking (116 moving held-out states, benchmarks/results/ranking_paired.*): tilt rho +0.056 over round 2,
# and +0.034 with training seed 1 for both recipes; the cost-rank gain (+0.040) is within seed noise
# (-0.016 at seed 1). More rows did not help: + 240 kinematic-mppi states (branched train seed 4) and
# 64 states driven by the round-2 latent planner (seed 3) ranked slightly worse (cost -0.029, ns).
# TAL and WM-VCT got the same rows: their 1-step loss has no use for a row of this kind, so they fine-tuned
# their round-2 weights on the 20-step unrolled loss over the same windows + rows, 3 epochs (TAL 670 s,
# WM-VCT 432 s). NOT SHIPPED: closed loop TAL 32 -> 29, WM-VCT 28 -> 27 of 45, no ranking gain either
# (models_ranking_rounds r3); their round-2 weights stay, the stronger competitors.
# Tried after round 3, NOT SHIPPED: the patch the cell reads (2026-12-25, Zen 5 EPYC; ranking_patch.*,
# models_ranking_patch_s{0,1}.*). MuJoCo itself on a map blurred by 4 cm ranks moving-rock samples only at
# cost rho 0.50-0.61 (ranking_ceiling_terrain*), so the cell's 4 cm patch might be what limits it. A/B from
# scratch on the same data ($DATA + 200 branched training states), patch 20 x 8 (4 cm, shipped) vs
# 40 x 16 (2 cm) vs 80 x 32 (1 cm), seeds 0 and 1, ~310 / 420 / 900 s each on one thread: 2 cm - 4 cm
# cost rho +0.028 (ns) / +0.058 on 112 fresh moving states (seed-to-seed -0.031); 1 cm adds nothing;
# the rollout costs 1.12x / 1.53x. Read through two strided 3 x 3 convolutions (--arch '{"patch_shape":
# [40, 16], "patch_encoder": "conv"}', ~710 s): +0.054 / +0.081 over the 4 cm MLP, top-8 +0.027 / +0.046.
# Closed loop (45 certified tasks x seeds 0-2, v2, K32-H10, this machine; model_rounds_patch.*): conv 2 cm
# 98, 4 cm MLP 91 (20:13, p = 0.30; training seed 1: 91 vs 89, 14:12; pooled 189 vs 180 of 270, 34:25,
# p = 0.30), the shipped round-3 cell 102, kinematic-mppi 94; neither small-data cell saw a slope
# course (slopes 4 and 0 of 15 vs round 3's 8). Next: round 3's recipe with the conv 2 cm patch, then a
# confirmatory closed-loop test on fresh seeds (done: step 12). Re-run (conv40; drop patch_encoder for p40):
#   $VP train verticoder-latent --data $DATA --backbone models/weights/verticoder --epochs 10 --horizon 20 \
#     --branched data/branched_train data/branched_train_s1 --seed 0 --threads 1 \
#     --arch '{"patch_shape": [40, 16], "patch_encoder": "conv"}' --out $RUNS/lat_conv40
BR="data/branched_train data/branched_train_s1 data/branched_train_s2"
if [ -n "${ROUND3:-1}" ]; then
  for S in 0 1 2; do
    N=$([ $S = 0 ] && echo 80 || ([ $S = 1 ] && echo 120 || echo 220))
    OUT=data/branched_train$([ $S = 0 ] || echo "_s$S")
    $VP collect --branched --policy kinematic-mppi --states $N --K 32 --H 15 --C 10 --stride 5 \
      --per-episode 8 --split train --seed $S --out "$OUT" --no-progress
  done
  COMMON="--data $R2 --seed $SEED --threads 1 --no-progress"
  train latent_r3 verticoder-latent --epochs 10 --horizon 20 --backbone models/weights/verticoder --branched $BR
  $PY -c "from vertiplan.models.verticoder_latent_train import export_latent as e; \
e('$RUNS/latent_r3/model', 'models/weights/verticoder-latent', 'models/weights/verticoder')"
  if [ -n "${R3_CANDIDATES:-}" ]; then  # the unshipped TAL / WM-VCT candidates (run checkpoints only)
    COMMON="--data $R2 --seed $SEED --threads 1 --no-progress --amp off --device cpu"
    train tal_r3 tal --init models/weights/tal --horizon 20 --epochs 3 --branched $BR
    train wmvct_r3 wmvct --init models/weights/wmvct --horizon 20 --epochs 3 --branched $BR
  fi
fi

# 12. round 4 (issue 21; 2026-12-25, Zen 5 EPYC, AVX-512 + bf16): round 3's data, the cell reading a 40 x 16
# patch (2 cm) through two strided 3 x 3 convolutions (LatentConfig.patch_encoder = "conv"). Declared before
# training (commit 381bf23): training seeds 0 and 1; the seed with the higher cost rho on the fresh held-out
# sets goes on (seed 1); it ships if it ranks above round 3 and wins at least kinematic-mppi's count of a
# confirmatory closed-loop test on fresh episode seeds. The round-2 collections of step 10 were re-collected
# for it with the round-3 planner driving (this machine had none; a rerun of the whole script collects them
# with the round-1 planner, as the shipped round 2 did): 38,362 windows + 13,440 branched rows.
# Shipped run (2 shared cores, one torch thread per seed, both seeds at once, load ~2): 1,600 s (seed 0),
# 1,506 s (seed 1; ctx of the windows 110 s, copied from seed 0's folder). Collection that day, 3 jobs on
# 2 cores: slope teleop 57 s, kinematic-mppi slopes / rocks 2 / 1.3 min, round-3 planner slopes / rocks
# 17 / 8 min, branched train seed 2 (220 states) 14 min.
# Ranking, 112 fresh moving-rock states (benchmarks/results/ranking_r4.*): seed 1 - round 3 cost rho +0.051
# [+0.007, +0.095], top-8 +0.036; over kinematic cost +0.071, tilt +0.065, top-8 +0.041 (every CI above 0;
# seed 0: +0.043 / +0.066 / +0.040). Confirmatory (45 certified tasks x fresh episode seeds 15-24, 450
# pairs, K32-H10, v2; model_rounds_r4_confirm.*): r4 335, kinematic-mppi 322 (49:36, p = 0.19): ships. A second
# declared test on seeds 25-44 (900 pairs; model_rounds_r4_confirm2.*): r4 664, kinematic-mppi 635 (101:72, p = 0.033).
# Rollout cost: 1.36-1.39x the 4 cm MLP cell (the ranking runs' rollout_seconds, models_ranking_r4_s*.json).
# Correction: those "45 certified tasks" held 5 uncertified ones (a task-selection bug in cost_sets.py, fixed
# later that day). On the 40 certified: seeds 15-24 r4 320, kinematic 308 (45:33, p = 0.21); seeds 25-44
# r4 636, kinematic 611 (94:69, p = 0.060) -- neither test reaches p < 0.05 (the tables are recounted).
# The declared whole-suite test (all 229 certified tasks x fresh seeds 45-47, 687 pairs; model_rounds_r4_suite.*):
# r4 585, kinematic-mppi 534 (88:37, p = 5.8e-6).
# ompl-latent r4 386, ompl-kinematic 374 (seeds 45-46, p = 0.21); seed 45: r4 190, TAL 180, WM-VCT 169 (round 2).
# Exploratory, not shipped: the same recipe with --arch '{"patch_shape": [80, 32], "patch_encoder": "conv"}' (1 cm,
# seed 1, 1,768 s on 2 threads) ranks as the 2 cm cell (ranking_c80.*, all ns) and drives 179 vs 190 (seed 45).
if [ -n "${ROUND4:-1}" ]; then
  COMMON="--data $R2 --seed ${R4_SEED:-1} --threads 1 --no-progress"
  train latent_r4 verticoder-latent --epochs 10 --horizon 20 --backbone models/weights/verticoder --branched $BR \
    --arch '{"patch_shape": [40, 16], "patch_encoder": "conv"}'
  $PY -c "from vertiplan.models.verticoder_latent_train import export_latent as e; \
e('$RUNS/latent_r4/model', 'models/weights/verticoder-latent', 'models/weights/verticoder')"
fi
