#!/usr/bin/env bash
# One prepared GPU check of the batch paths (README, "Robustness studies, and
# several GPUs"): a few minutes on one GPU. From the repository root:
#
#   python -m pip install -e . "jax[cuda12]" && bash scripts/gpu_check.sh [OUT_DIR]
#
# It runs `bench study` in float32 on both plants at 1e7 trials (and the
# discrete plant at 1e8), and `bench sim`, each as JSON into OUT_DIR
# (default gpu-check-<date>), then prints trials per minute and the ratio to
# the 2-core CPU figures the README records (CPU_* below, measured
# 2026-12-15 with `bench study --n-trials 1000000`). Nothing else is written.
set -euo pipefail
out="${1:-gpu-check-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$out"
python - <<'PY'
import jax
devices = jax.devices()
print(f"gpu_check: jax {jax.__version__}, devices {devices}")
if devices[0].platform != "gpu":
    raise SystemExit("gpu_check: no GPU visible to JAX (install jax[cuda12]); nothing run")
PY
run() {  # name, then the bench arguments
  local name="$1"; shift
  echo "gpu_check: $name: diffmuscle bench $*" >&2
  python -m diffmuscle bench "$@" --json > "$out/$name.json"
}
run study_discrete_1e7 study --plant discrete --n-trials 10000000 --max-memory-mb 8192
run study_continuous_1e7 study --plant continuous --n-trials 10000000 --max-memory-mb 8192
run study_discrete_1e8 study --plant discrete --n-trials 100000000 --max-memory-mb 16384
run sim sim --batches 1000,100000,1000000
python - "$out" <<'PY'
import json, sys
from pathlib import Path

# trials per second of `bench study`, float32, 1e6 trials, on this project's 2-core CPU (2026-12-15)
CPU_TRIALS_PER_S = {"discrete": 1e6 / 1.51, "continuous": 1e6 / 4.41}
out = Path(sys.argv[1])
for name in ("study_discrete_1e7", "study_continuous_1e7", "study_discrete_1e8"):
    f = json.loads((out / f"{name}.json").read_text())
    plant = f["plant"]
    per_min = f["trials_per_s"] * 60.0
    print(f"{name}: {f['trials']:.0e} trials in {f['seconds']:.1f} s: {per_min:.3g} trials/min, "
          f"{f['trials_per_s'] / CPU_TRIALS_PER_S[plant]:.0f}x the 2-core CPU; peak RSS {f.get('peak_rss_mb', float('nan')):.0f} MB"
          f"{'; goal 1e9/min met' if per_min >= 1e9 else '; goal 1e9/min not met'}")
print(f"sim: see {out / 'sim.json'}")
PY
