#!/usr/bin/env bash
# On a machine with a CUDA GPU: the GPU tests of training and evaluation, then the training
# throughput of every policy at the paper preset's shapes (200 x 320 frames, 512 a step) on
# the GPU, in float32 and with the CNN in bfloat16 (--amp), next to the bare CNN.
#
#     scripts/gpu_check.sh [PYTHON]        (default: .venv/bin/python, else python3)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
"$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else "gpu_check: torch sees no CUDA GPU")'
"$PY" -c 'import torch; print("torch", torch.__version__, "on", torch.cuda.get_device_name(0))'
"$PY" -m pytest -q -rs tests/training/test_device.py tests/evaluation/test_device.py
"$PY" benchmarks/bench_train.py --preset paper --device cuda --steps 20
"$PY" benchmarks/bench_train.py --preset paper --device cuda --steps 20 --amp
