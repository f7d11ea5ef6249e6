#!/usr/bin/env bash
# GPU readiness check of the corridor QP and the stage-2 step (see bench/gpu_check.py).
# On a CUDA machine:   bash bench/gpu_check.sh
# Without a GPU:       bash bench/gpu_check.sh --cpu   (a smoke test; exits 2 without --cpu)
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="${PYTHONPATH:-$(pwd)/src}"
python -c "import torch; print('# nvidia:', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none')"
exec timeout "${GPU_CHECK_TIMEOUT_S:-480}" python bench/gpu_check.py "$@"
