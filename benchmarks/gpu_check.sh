#!/usr/bin/env bash
# GPU check on a bare machine: install the project from its own files, run the deployment-latency protocol
# (reference config: three 256 px views, V-JEPA 2.1 ViT-L, predictor 24x1024, expert 24x512, bf16; 3
# processes x (10 warm-up + up to 100 timed calls) per variant) and a short training-throughput run (LIBERO
# reference config, bf16 autocast) and the served latency of the reference config (vjepa-wam serve, openpi's
# websocket protocol, against the same policy in-process; needs websockets and msgpack), writing JSON to OUT_DIR.
# Designed to finish in under 7 minutes.
#
#   benchmarks/gpu_check.sh OUT_DIR                # on the GPU machine
#   benchmarks/gpu_check.sh OUT_DIR --cpu-smoke    # the same script end to end on a CPU (tiny configs)
#
# Needs only a system Python 3.10-3.12 with torch (CUDA build) already installed: nothing is downloaded.
# The project is installed with `pip install --no-deps --no-index -e .`; if pip cannot (no setuptools, an
# externally managed interpreter), the repository is put on PYTHONPATH instead (the benchmarks need torch
# only; psutil is optional).  Set PYTHON to pick the interpreter.  Exit status: 0 if every step wrote its
# JSON, 1 if a step failed (the others still run), 2 on usage errors, 3 without torch, 4 without CUDA.
# Outputs: OUT_DIR/latency_<gpu>.json, OUT_DIR/train_<gpu>.json, OUT_DIR/serve_<gpu>_reference.json,
# OUT_DIR/environment.txt, OUT_DIR/gpu_check.log.
set -uo pipefail

usage() { echo "usage: $0 OUT_DIR [--cpu-smoke]" >&2; exit 2; }
[[ $# -ge 1 && $# -le 2 ]] || usage
OUT=$1
SMOKE=0
if [[ $# -eq 2 ]]; then [[ $2 == --cpu-smoke ]] || usage; SMOKE=1; fi
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PY=$(command -v "${PYTHON:-python3}") || { echo "no Python interpreter '${PYTHON:-python3}'" >&2; exit 3; }
[[ $PY == /* ]] || PY=$PWD/$PY
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
LOG=$OUT/gpu_check.log
: >"$LOG"
START=$(date +%s)
log() { echo "[gpu_check $(($(date +%s) - START))s] $*" | tee -a "$LOG" >&2; }

if ! "$PY" -c "import torch" 2>>"$LOG"; then
  log "ERROR: '$PY' cannot import torch. This machine has no internet, so nothing can be installed from an"
  log "index: copy torch wheels (and their nvidia-* CUDA dependencies) here and run"
  log "  $PY -m pip install --no-index --find-links WHEEL_DIR torch"
  log "or point PYTHON at an interpreter that has torch, then rerun $0."
  exit 3
fi
if [[ $SMOKE -eq 0 ]] && ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  log "ERROR: torch has no CUDA device here (torch.cuda.is_available() is False); for a CPU run use --cpu-smoke"
  exit 4
fi

export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONUNBUFFERED=1
export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/vjepa_wam_inductor}  # shared by the 3 processes
cd "$REPO"
installed_here() {  # vjepa_wam importable from this checkout (outside the repo, so the cwd does not count)
  (cd / && "$PY" -c "import sys, pathlib, vjepa_wam; sys.exit(pathlib.Path(vjepa_wam.__file__).resolve().parents[1] != pathlib.Path('$REPO'))") 2>/dev/null
}
if installed_here; then
  log "vjepa_wam is already installed from $REPO"
elif "$PY" -m pip install --no-deps --no-index --no-build-isolation -q -e . >>"$LOG" 2>&1; then
  log "installed the project: pip install --no-deps -e ."
else
  export PYTHONPATH=$REPO${PYTHONPATH:+:$PYTHONPATH}
  log "pip could not install the project (see the log); using PYTHONPATH=$REPO"
fi
"$PY" -c "import vjepa_wam.models, vjepa_wam.encoders" 2>>"$LOG" || { log "ERROR: vjepa_wam does not import"; exit 1; }

{
  "$PY" -c "import sys, torch; print('python', sys.version.split()[0], '| torch', torch.__version__, '| cuda', torch.version.cuda, '| device', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'cpu')"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit,driver_version --format=csv
  git -C "$REPO" rev-parse HEAD 2>/dev/null
} >"$OUT/environment.txt" 2>&1
log "$(head -1 "$OUT/environment.txt")"

if [[ $SMOKE -eq 1 ]]; then  # same code paths, CPU-sized configs; CUDA-only variants are recorded as skipped
  LATENCY=(--device cpu --processes 3 --warmup 1 --calls 3 --threads 1 --process-timeout-s 240)
  TRAIN=(--device cpu --warmup 1 --steps 2 --threads 1 --amp on --variants cached,cached_ckpt,online)
  SERVE=(--policy cpu --device cpu --calls 3 --warmup 1 --seconds 1 --rounds 1 --threads 1)
  LAT_LIMIT=900; TRAIN_LIMIT=300; SERVE_LIMIT=300
else  # expected ~3 min of latency (3 processes) + ~1.5 min of training; capped at 4.25 + 1.3 min
  LATENCY=(--device cuda --processes 3 --warmup 10 --calls 100 --budget-s 2.5 --process-timeout-s 110 --total-timeout-s 225)
  TRAIN=(--device cuda --warmup 3 --steps 10 --budget-s 2.5 --variants cached,cached_ckpt,online,cached_compile)
  SERVE=(--policy reference --device cuda --dtype bfloat16 --calls 50 --warmup 10 --seconds 4 --rounds 1 --threads 4)
  LAT_LIMIT=255; TRAIN_LIMIT=80; SERVE_LIMIT=100
fi

STATUS=0
log "latency protocol: benchmarks/latency.py ${LATENCY[*]}"
timeout "$LAT_LIMIT" "$PY" benchmarks/latency.py "${LATENCY[@]}" --out "$OUT" >>"$LOG" 2>&1 || { STATUS=1; log "latency step FAILED (see $LOG)"; }
log "training throughput: benchmarks/train.py ${TRAIN[*]}"
timeout "$TRAIN_LIMIT" "$PY" benchmarks/train.py "${TRAIN[@]}" --out "$OUT" >>"$LOG" 2>&1 || { STATUS=1; log "training step FAILED (see $LOG)"; }
log "served latency: benchmarks/serve.py ${SERVE[*]}"
if "$PY" -c "import websockets, msgpack" 2>>"$LOG"; then
  timeout "$SERVE_LIMIT" "$PY" benchmarks/serve.py "${SERVE[@]}" --out "$OUT" >>"$LOG" 2>&1 || { STATUS=1; log "serve step FAILED (see $LOG)"; }
else
  STATUS=1; log "serve step SKIPPED: websockets / msgpack missing (copy their wheels here: websockets==17.4 msgpack==1.2.4)"
fi

"$PY" - "$OUT" <<'EOF' 2>>"$LOG" | tee -a "$LOG"
import json, sys
from pathlib import Path
for path in sorted(Path(sys.argv[1]).glob("*.json")):
    data = json.loads(path.read_text())
    print(f"== {path.name} ({data.get('machine', {}).get('gpu', 'cpu')})")
    rt = data.get("round_trip")
    if rt:
        print(f"  in-process p50 {rt['in_process']['p50_ms']:9.3f} ms  served p50 {rt['served']['p50_ms']:9.3f} ms"
              f"  p95 {rt['served']['p95_ms']:9.3f} ms  overhead {rt['overhead_fraction_of_in_process_p50']:.3f}"
              f"  4 clients / 1: {data['throughput']['speedup_4_clients_vs_1']}")
    for name, v in data.get("variants", {}).items():
        if "p50_ms" in v:
            print(f"  {name:30s} p50 {v['p50_ms']:9.3f} ms  p95 {v['p95_ms']:9.3f} ms  alloc {v.get('allocated_gib', '-')} GiB"
                  f"  frac.peak {v.get('fraction_of_peak_at_p50', '-')}  diff {v.get('max_abs_diff_vs_reference_fp32', '-')}")
        elif "samples_per_s" in v:
            print(f"  {name:30s} {v['samples_per_s']:9.2f} samples/s  {v['achieved_tflops']} TFLOP/s"
                  f"  MFU {v.get('model_flops_utilization', '-')}  LIBERO recipe {v.get('libero_recipe_hours_on_8_devices', '-')} h")
        else:
            print(f"  {name:30s} {v.get('error') or v.get('skipped')}")
EOF
log "done in $(($(date +%s) - START)) s, status $STATUS; results in $OUT"
exit $STATUS
