#!/usr/bin/env bash
# Normalisation adaptation, issue 38: frozen vs `norm-only` vs the paper's loop with train norm
# (`predlast+enclast`, the project's defaults), seeds 0-2 x 50, 20 MPC steps, GD, shipped checkpoints.
# The paper's loop with eval norm (today's) is in results/pusht/*_gd.json and results/pushobj/turn0.5_*_gd.json,
# on the same episodes. Usage: bash results/norm/run.sh [queue]  (queues 1-3, one core each)
# Table: python -m adajepa_mini tables adaptation results/norm/adaptation_norm.md results/norm/*_gd.json --clean results/norm/pusht_clean_gd.json
set -euo pipefail
cd "$(dirname "$0")/../.."
run() { .venv/bin/python -m adajepa_mini --threads 1 compare --planner gd --episodes 50 --seeds 0,1,2 --batch 50 \
        --quiet --presets norm-only,predlast+enclast "$@"; }
T="--checkpoint adajepa_mini/checkpoints/pusht.pt --shape T"
O="--checkpoint adajepa_mini/checkpoints/pushobj.pt --goal-min-block-turn 0.5"
q1() {
  run $T --shift dark --out results/norm/pusht_dark_gd.json
  run $T --out results/norm/pusht_clean_gd.json
  run $O --shape T --out results/norm/pushobj_T_gd.json
  run $O --shape Z --out results/norm/pushobj_Z_gd.json
}
q2() {
  run $T --shift snp5 --out results/norm/pusht_snp5_gd.json
  run $O --shape L --out results/norm/pushobj_L_gd.json
  run $O --shape + --out results/norm/pushobj_+_gd.json
}
M="--checkpoint adajepa_mini/checkpoints/pointmaze.pt --env pointmaze"
q3() {  # PointMaze: its encoder's BatchNorm statistics follow too (the shifts are physical, not visual)
  run $M --maze medium --damping-scale 50 --out results/norm/pointmaze_damping50_gd.json
  run --checkpoint adajepa_mini/checkpoints/pointmaze_diverse.pt --env pointmaze --maze heldout \
      --out results/norm/pointmaze_heldout_gd.json
}
case "${1:-all}" in 1) q1 ;; 2) q2 ;; 3) q3 ;; all) q1; q2; q3 ;; *) echo "queue: 1, 2, 3 or all" >&2; exit 2 ;; esac
