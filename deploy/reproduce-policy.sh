#!/usr/bin/env bash
# Trains the base policy from nothing on the current simulator: expert demonstrations, behaviour
# cloning, then DAgger rounds (the policy drives, the expert labels the states it visits), each
# fine-tuning the previous checkpoint at a lower learning rate. After the behaviour cloning
# and after each round the checkpoint's greedy success is measured on validation seeds, and
# the best one is kept; the script ends with that one's greedy success per task on the
# evaluation seeds, from `verispace bench sim`.
#
#   deploy/reproduce-policy.sh [--work DIR] [--demos N] [--steps N] [--rounds N]
#                              [--round-steps N] [--dagger-episodes N] [--select-episodes N]
#                              [--bench-episodes N]
#
#   --work DIR            where the data, the checkpoint (DIR/policy) and the logs go
#                         (default data/policy-repro; an existing DIR/policy is resumed)
#   --demos N             expert demonstrations per task (default 250)
#   --steps N             behaviour-cloning steps on the demonstrations at lr 1e-3 (default 24000)
#   --rounds N            DAgger rounds after it (default 0)
#   --round-steps N       training steps per DAgger round at lr 3e-4 (default 2000)
#   --dagger-episodes N   DAgger episodes per task per round (default 80)
#   --select-episodes N   greedy validation episodes per task (seeds from 500 000, which
#                         neither the training nor the evaluation uses) after each stage; the
#                         checkpoint that succeeds most often is copied to DIR/best (default
#                         25; 0 skips the validation and the last checkpoint is benchmarked)
#   --bench-episodes N    greedy evaluation episodes per task at the end (default 50; 0 skips it)
#
# With the defaults it takes about 4 h 30 min on two 2.0 GHz cores: 24 minutes for the
# demonstrations, 9-11 minutes per 1 000 training steps, 6 minutes for the validation and
# 15 for the closing bench. Each DAgger round adds 35-40 minutes.
# DAgger collections run as two processes of two tasks each.
set -euo pipefail
cd "$(dirname "$0")/.."

work=data/policy-repro
demos=250
steps=24000
rounds=0
round_steps=2000
dagger_episodes=80
select_episodes=25
bench_episodes=50
while [ $# -gt 0 ]; do
  case "$1" in
    --work) work="$2"; shift 2 ;;
    --demos) demos="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --rounds) rounds="$2"; shift 2 ;;
    --round-steps) round_steps="$2"; shift 2 ;;
    --dagger-episodes) dagger_episodes="$2"; shift 2 ;;
    --select-episodes) select_episodes="$2"; shift 2 ;;
    --bench-episodes) bench_episodes="$2"; shift 2 ;;
    -h|--help) sed -n '2,29p' "$0"; exit 0 ;;
    *) echo "unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

cargo build --release --bin verispace
verispace=target/release/verispace
ckpt="$work/policy"
mkdir -p "$work"
say() { echo "[$(date -u +%H:%M:%S)] $*"; }

# The demonstrations come from the training seeds 0..N; evaluation seeds start at 1 000 000.
if [ ! -f "$work/demos/spoon.hdf5" ]; then
  say "collecting $demos demonstrations per task into $work/demos"
  "$verispace" collect --episodes "$demos" --out "$work/demos"
fi

# The step the checkpoint has reached (0 before the first).
steps_done() {
  if [ -f "$ckpt/train_state.json" ]; then
    sed -n 's/^  "step": \([0-9]*\),$/\1/p' "$ckpt/train_state.json"
  else
    echo 0
  fi
}

# Every run writes a checkpoint each 1 000 steps and `--resume` continues from the last one,
# so an interrupted reproduction picks up where it stopped.
train() {
  local data="$1" total="$2" lr="$3" decay="$4"
  local resume=()
  if [ -f "$ckpt/train_state.json" ]; then
    local done_steps
    done_steps=$(steps_done)
    if [ "$done_steps" -ge "$total" ]; then
      say "$ckpt has reached step $done_steps (of $total): not training on $data again"
      return
    fi
    resume=(--resume)
  fi
  say "training on $data to step $total at lr $lr"
  "$verispace" train-policy --data "$data" --out "$ckpt" "${resume[@]}" --steps "$total" \
    --lr "$lr" --decay-steps "$decay" --checkpoint-every 1000 --parallel-decoding
}

average_of() { sed -n 's/.*"base_greedy_average":\([0-9.eE+-]*\).*/\1/p' "$1"; }

# Measures the checkpoint of stage $1, which ended at step $2, on the validation seeds, and
# copies it to $work/best when it succeeds more often than the best so far (the earlier stage
# wins a tie), so that a round that makes the policy worse cannot lose a better checkpoint.
# A stage measured before is not measured again; one the checkpoint has moved past cannot be.
validate() {
  local stage="$1" at_step="$2"
  local result="$work/validation-$stage.json"
  if [ "$select_episodes" -eq 0 ] || [ -f "$result" ]; then return; fi
  if [ "$(steps_done)" -ne "$at_step" ]; then
    say "$ckpt is at step $(steps_done), not $at_step: $stage cannot be validated any more"
    return
  fi
  say "validating $stage: greedy success over $select_episodes episodes per task"
  "$verispace" bench sim --json --episodes 1 --policy "$ckpt" \
    --policy-episodes "$select_episodes" --policy-first-seed 500000 > "$result.partial"
  local average best=-1
  average=$(average_of "$result.partial")
  if [ -z "$average" ]; then echo "no base_greedy_average in $result.partial" >&2; exit 1; fi
  if [ -f "$work/best/validation.json" ]; then best=$(average_of "$work/best/validation.json"); fi
  # The averages are means of per-task rates, so a tie can differ in the last bits
  # (0.48000000000000004 against 0.48); only a real improvement replaces the best.
  if awk -v a="$average" -v b="$best" 'BEGIN { exit !(a > b + 1e-9) }'; then
    say "$stage: $average on the validation seeds, the best so far (before: $best); kept in $work/best"
    rm -rf "$work/best.new"
    cp -r "$ckpt" "$work/best.new"
    cp "$result.partial" "$work/best.new/validation.json"
    echo "$stage" > "$work/best.new/stage"
    rm -rf "$work/best"
    mv "$work/best.new" "$work/best"
  else
    say "$stage: $average on the validation seeds, not above the best so far ($best)"
  fi
  mv "$result.partial" "$result"
}

train "$work/demos" "$steps" 0.001 1500
validate behaviour-cloning "$steps"

# Each round's DAgger data is collected from the current checkpoint, on seeds of its own, and
# the next run trains on the demonstrations and every round's data so far (a directory of links).
total="$steps"
mix="$work/mix-0"
mkdir -p "$mix"
for t in carrot eggplant stack spoon; do ln -sf "../demos/$t.hdf5" "$mix/$t.hdf5"; done
for round in $(seq 1 "$rounds"); do
  dagger="$work/dagger-$round"
  if [ ! -f "$dagger/.done" ]; then
    say "DAgger round $round: $dagger_episodes episodes per task from $ckpt into $dagger"
    rm -rf "$dagger"
    seed=$((8000 + 1000 * round))
    RAYON_NUM_THREADS=1 "$verispace" collect --tasks carrot,eggplant --episodes "$dagger_episodes" \
      --first-seed "$seed" --dagger-policy "$ckpt" --dagger-share 0.7 --out "$dagger" &
    first=$!
    RAYON_NUM_THREADS=1 "$verispace" collect --tasks stack,spoon --episodes "$dagger_episodes" \
      --first-seed "$seed" --dagger-policy "$ckpt" --dagger-share 0.7 --out "$dagger"
    wait "$first"
    touch "$dagger/.done"
  fi
  next="$work/mix-$round"
  mkdir -p "$next"
  cp -P "$mix"/*.hdf5 "$next"/
  for t in carrot eggplant stack spoon; do
    ln -sf "../dagger-$round/$t.hdf5" "$next/$t-dagger-$round.hdf5"
  done
  mix="$next"
  total=$((total + round_steps))
  train "$mix" "$total" 0.0003 1000
  validate "dagger-$round" "$total"
done

chosen="$ckpt"
if [ "$select_episodes" -gt 0 ] && [ -d "$work/best" ]; then
  chosen="$work/best"
  say "the best checkpoint on the validation seeds is $(cat "$chosen/stage")'s"
fi
if [ "$bench_episodes" -gt 0 ]; then
  say "greedy success of $chosen over $bench_episodes episodes per task (evaluation seeds)"
  "$verispace" bench sim --json --episodes 1 --policy "$chosen" \
    --policy-episodes "$bench_episodes" | tee "$work/bench.json"
fi
say "done: $chosen"
