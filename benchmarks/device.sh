#!/usr/bin/env bash
# Training and analysis throughput on the CPU and on the GPU, side by side, as one table.
#
#   bash benchmarks/device.sh [--episodes N]
#
# Needs a machine where torch sees a CUDA GPU; elsewhere it says so and exits 0. Runs
# benchmarks/bench_train.py --quick on cpu and on cuda (N_e = 20 x 30 seeds in lockstep, and one
# seed alone; 5 SCG iterations) and prints seconds per episode and agent-steps per second.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
EPISODES=2
if [[ "${1:-}" == "--episodes" ]]; then EPISODES="$2"; fi
if ! "$PY" -c "import torch" 2>/dev/null; then
    echo "benchmarks/device.sh: $PY cannot import torch: activate the project's environment" \
         "(or set PYTHON=...)" >&2
    exit 2
fi
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "benchmarks/device.sh needs a machine where torch sees a CUDA GPU; this one has none:"\
         "nothing measured"
    exit 0
fi
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}$PWD:$PWD/benchmarks"
for device in cpu cuda; do
    "$PY" benchmarks/bench_train.py --quick --threads "$(nproc)" --episodes "$EPISODES" \
        --device "$device" --json "$OUT/train-$device.json" >"$OUT/train-$device.log"
    "$PY" benchmarks/bench_analysis.py --threads "$(nproc)" --updates 300 --naive-updates 1 \
        --device "$device" --json "$OUT/analysis-$device.json" >"$OUT/analysis-$device.log"
done
"$PY" - "$OUT" <<'PYEOF'
import json, sys, torch
from pathlib import Path
out = Path(sys.argv[1])
rows = [{**json.loads((out / f"train-{d}.json").read_text()),
         **{f"analysis_{k}": v for k, v in
            json.loads((out / f"analysis-{d}.json").read_text()).items()}}
        for d in ("cpu", "cuda")]
print(f"device: {torch.cuda.get_device_name(0)}; torch threads {rows[0]['threads']}")
print(f"{'benchmark':<38}{'cpu':>12}{'cuda':>12}{'cuda/cpu':>10}")
for key, label in (("episode_seconds_e20_r30", "train s/episode N_e=20 R=30"),
                   ("episode_seconds_e20_r1", "train s/episode N_e=20 R=1"),
                   ("lockstep_agent_steps_per_s", "train agent-steps/s R=30"),
                   ("analysis_q_values_evaluations_per_second",
                    "analysis Q evaluations/s (50 members)")):
    a, b = rows[0][key], rows[1][key]
    print(f"{label:<38}{a:>12.4g}{b:>12.4g}{b / a:>10.2f}")
PYEOF
