#!/usr/bin/env bash
# The GPU checks, for a machine with a CUDA GPU and a CUDA build of torch: the CUDA test
# of the noise stream (drawn on the device, simulate there), then the GPU forward rows
# (bench.py --only gpu: 10^4 to 10^6 paths, noise drawn on the GPU, one CPU-noise row).
# Writes ${OUT:-benchmarks/results}/gpu-<host>.json. A few minutes: four shapes to compile.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name(0))"
python -m pytest -q -p no:cacheprovider tests/test_noise.py -k gpu
python benchmarks/bench.py --only gpu --out "${OUT:-benchmarks/results}/gpu-$(hostname).json"
