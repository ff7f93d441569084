#!/usr/bin/env bash
# The paper's pixel protocol (Figures 3, 4b and 10; docs/reproduction.md, "Pixels"), on a GPU
# when torch sees one: N_e in {1, 5, 10, 20, 50}, SEEDS seeds each (default 10), 1.5e6 steps per
# run, then the analysis, the training figures and Figure 10.
#
#   bash benchmarks/reproduce_pixels.sh [OUT] [SEEDS]      # default runs/pixels-paper 10
#
# It first measures one episode of every ensemble size on this machine's device and prints the
# whole protocol's expected time (benchmarks/bench_pixels.py --parts projection). Every size
# trains all its seeds in lockstep; the runs are resumable: run the script again (it passes
# --resume) to continue after a stop.
set -euo pipefail
OUT=${1:-runs/pixels-paper}
SEEDS=${2:-10}
DEVICE=$(python -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")
echo "device: $DEVICE"
python benchmarks/bench_pixels.py --parts projection --device "$DEVICE" --seeds "$SEEDS" \
    --json "benchmarks/results/projection-$DEVICE.json"
LAST=$((SEEDS - 1))
for N in 1 5 10 20 50; do
    # One size at a time: each trains its seeds in lockstep on the device.
    if [ -d "$OUT/swingup-pixels-crowddqn-e$N-s0" ]; then RESUME=--resume; else RESUME=; fi
    volatility train swingup-pixels --ensemble-size "$N" --seeds "0-$LAST" --steps 1500000 \
        --device "$DEVICE" --out "$OUT" $RESUME
done
volatility analyze "$OUT" --device "$DEVICE"
volatility plot "$OUT"
volatility features "$OUT/swingup-pixels-crowddqn-e50-s0"
