#!/usr/bin/env bash
# The paper's BipedalWalker protocol (Figures 4 and 5; docs/reproduction.md, "BipedalWalker"; the
# DDPG preset "paper", whatever the default is),
# on a GPU when torch sees one: DDPG with N_e in {1, 5, 10, 20, 50} critics, SEEDS seeds each
# (default 10), STEPS steps per run (default 1e6, the budget of rl-baselines3-zoo's scores), then
# the training figures, Figure 5 and the continuous-action volatility analysis.
#
#   bash benchmarks/reproduce_biped.sh [OUT] [SEEDS] [STEPS]   # default runs/biped-paper 10 1000000
#
# Every seed is its own run (the walker's episodes have their own lengths); the sizes run one
# after another, PARALLEL (default: the CPU count / 2, at most 8) seeds at a time, each with one
# torch thread for the environment. The runs are resumable: run the script again (it passes
# --resume) to continue after a stop.
set -euo pipefail
OUT=${1:-runs/biped-paper}
SEEDS=${2:-10}
STEPS=${3:-1000000}
DEVICE=$(python -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")
PARALLEL=${PARALLEL:-$(python -c "import os; print(max(1, min(8, os.cpu_count() // 2)))")}
mkdir -p "$OUT"
echo "device: $DEVICE, $PARALLEL seeds at a time"
for N in 1 5 10 20 50; do
    for ((S = 0; S < SEEDS; S++)); do
        if [ -d "$OUT/bipedalwalker-v3-ddpg-e$N-s$S" ]; then RESUME=--resume; else RESUME=; fi
        volatility train ddpg --preset paper --env BipedalWalker-v3 --ensemble-size "$N" --seeds "$S" \
            --steps "$STEPS" --device "$DEVICE" --threads 1 --out "$OUT" --no-progress \
            $RESUME > "$OUT.e$N-s$S.log" 2>&1 &
        while [ "$(jobs -rp | wc -l)" -ge "$PARALLEL" ]; do sleep 5; done
    done
    wait
done
volatility plot "$OUT"
volatility analyze "$OUT" --device "$DEVICE"
