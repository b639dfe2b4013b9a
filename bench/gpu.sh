#!/usr/bin/env bash
# GPU checks of issue 9 as one prepared script (<= 8 minutes): prints one JSON document
# (renderer CPU/GPU agreement, fit iterations/s for the fast and paper presets at R=128,
# paper128 training it/s and s/sample, peak GPU memory). See bench/gpu.py.
# Needs CUDA torch and Mitsuba's cuda_ad_rgb: docker/Dockerfile.gpu, or on a CUDA machine
#   TORCH_INDEX_URL= bash scripts/setup.sh   (the default index's Linux torch is the CUDA build)
# Usage: bash bench/gpu.sh [--resolution 128] ;  CPU self-check: bash bench/gpu.sh --device cpu --resolution 16 --quick
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export IGL_NUM_THREADS=1 PREFECT_SERVER_ANALYTICS_ENABLED=false
# the sections carry their own limits (90+90+150+120+150 s); this one bounds the whole run
exec timeout "${GPU_BENCH_TIMEOUT:-480}" "$PY" bench/gpu.py "$@"
