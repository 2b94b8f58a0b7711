#!/usr/bin/env bash
# The main job on CPU, end to end: set up the venv, record Fetch expert demonstrations in MuJoCo,
# train CT-VAM (small preset) with lerobot-train, evaluate it with async FCI in the sim, print the table.
# All outputs go under one directory: $1 (default outputs/main_job); a previous run there is replaced.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="$(realpath -m "${1:-outputs/main_job}")"
TASKS=reach,push,pick_and_place
STEPS="${CTVAM_STEPS:-5500}"          # about 15 minutes of training on a 2-core AMD EPYC (docs/main_job.md)
LR="${CTVAM_LR:-1e-3}"                # the small preset's
EPISODES="${CTVAM_EPISODES:-200}"     # demonstrations: push 3x, pick_and_place 2x, reach 4x (short episodes)
EVAL_EPISODES="${CTVAM_EVAL_EPISODES:-50}"
PLAN="${CTVAM_PLAN:-40}"              # the plan target's horizon in steps, a multiple of the chunk's 8 (0: off)
# CTVAM_AUX=1: the encoder also learns to predict the block and goal positions the simulator recorded, a
# training-only target a real robot's dataset does not have (docs/main_job.md, "The auxiliary target").
# It takes the encoder's perception head in place of the plan target (the two are exclusive).
AUX_ARGS=()
if [[ "${CTVAM_AUX:-0}" == 1 ]]; then AUX_ARGS=(--policy.aux_target_key=observation.environment_state); PLAN=0; fi
TARGET="${AUX_ARGS[*]:-pixels alone}"
if [[ "$PLAN" != 0 ]]; then TARGET="pixels alone, plan target to $PLAN steps"; fi

bash examples/setup_venv.sh
BIN="${CTVAM_VENV:-$HOME/.venvs/ctvam}/bin"
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled PYTHONUNBUFFERED=1  # progress lines as they come
# LeRobot switches datasets' progress bars back on after each load (SuppressProgressBars), and merging the
# recording's shards would print hundreds of them; the env var has priority, the filter (added to any the
# user set) drops its warning.
export HF_DATASETS_DISABLE_PROGRESS_BARS=1 PYTHONWARNINGS="${PYTHONWARNINGS:+$PYTHONWARNINGS,}ignore:Cannot enable progress bars"
rm -rf "$OUT/train" "$OUT/eval"
mkdir -p "$OUT"
start=$SECONDS

echo "== [1/3] recording expert episodes: reach $((4 * EPISODES)), push $((3 * EPISODES)), pick_and_place $((2 * EPISODES)) -> $OUT/data"
# PNG frames (no codec blur on the block's edges), and the block and goal positions for CTVAM_AUX=1.
# One recording process per task, sharing the two cores (with two, one records reach and then
# pick_and_place while the other records push), merged into the same dataset as one process writes.
# Push gets the most: its expert needs the block placed within a centimetre (docs/main_job.md).
"$BIN/ctvam-record" --env.type=fetch --tasks="$TASKS" --episodes_per_task="$((3 * EPISODES))" \
    --episodes="{reach: $((4 * EPISODES)), pick_and_place: $((2 * EPISODES))}" \
    --positions=true --repo_id=local/fetch_mt --root="$OUT/data" --seed=0 --overwrite=true --num_workers=3

echo "== [2/3] training CT-VAM (small preset, $STEPS steps at lr $LR, $TARGET) -> $OUT/train"
# Two torch threads and one data-loader worker: LeRobot 0.7 reads an action chunk's rows without decoding
# their camera frames, so the loader needs a fraction of a core (docs/benchmarks.md, b).
# The policy learns from what any LeRobot dataset has: the two cameras, the state, the task and the actions.
# Its encoder also learns where the demonstration goes after the chunk (the mean action of each window of 8
# up to 40 steps ahead, --policy.plan_target_horizon): push 26.7 -> 66.0 on the test seeds, three draws
# (docs/main_job.md). The small preset's convolutional stem and no random shift let the encoder place the
# block precisely (docs/results.md, rows 2-3). The preset's lr 1e-3 for 5500 steps (rows 7 and 15).
# A checkpoint every quarter for the learning curve. glibc's malloc keeps freed memory instead of handing it
# back to the kernel and faulting it in again at every step (docs/benchmarks.md, b).
GLIBC_TUNABLES=glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=4294967296 \
OMP_NUM_THREADS=2 "$BIN/lerobot-train" --policy.type=ctvam --policy.preset=small --policy.push_to_hub=false \
    "${AUX_ARGS[@]}" --policy.optimizer_lr="$LR" --policy.optimizer_lr_backbone="$LR" \
    --policy.plan_target_horizon="$PLAN" \
    --dataset.repo_id=local/fetch_mt --dataset.root="$OUT/data" \
    --steps="$STEPS" --batch_size=16 --num_workers=1 --log_freq=100 --save_freq="$((STEPS / 4))" \
    --output_dir="$OUT/train" --trackio.enable=false 2>&1 | tee "$OUT/train.log" | stdbuf -oL tr '\r' '\n' \
    | awk -v total="$STEPS" -v every="$(( (STEPS / 12 + 99) / 100 * 100 ))" '
        # LeRobot logs every 100 steps as "step:3K ... loss:0.123"; its progress bar has "[elapsed<eta".
        /Training:.*\[[0-9:]+</ { match($0, /\[[0-9:]+<[0-9:?]+/); clock = substr($0, RSTART + 1, RLENGTH - 1) }
        /step:[0-9.]+[KM]? .*loss:/ { step += 100; if (step % every == 0 || step == total) {
            match($0, /loss:[0-9.]+/); printf "step %d/%d  %s  elapsed<remaining %s\n", step, total, substr($0, RSTART, RLENGTH), clock; fflush() } }
        /End of training/ { print "training done"; fflush() }'

echo "== [3/3] evaluating with async FCI in the sim ($EVAL_EPISODES episodes per task, test seeds) -> $OUT/eval"
# The test seeds from 200000, which no choice of recipe used (recipes are chosen on seeds from 1000 by
# ctvam-bench recipes; the recording uses seeds below 1000).
"$BIN/ctvam-eval-async" --policy.path="$OUT/train/checkpoints/last/pretrained_model" \
    --env.type=fetch --env.task="$TASKS" --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size=1 \
    --modes='[fci]' --control_period_s=0.04 --overlap=4 --seed=200000 --output_dir="$OUT/eval"

echo "== main job done in $(( (SECONDS - start) / 60 )) min $(( (SECONDS - start) % 60 )) s; outputs in $OUT"
