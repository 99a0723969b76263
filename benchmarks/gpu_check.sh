#!/usr/bin/env bash
# The GPU check of issue 13, prepared for a session that is lent a GPU machine (the `device`
# tool): that machine has Python 3.12, PyTorch with CUDA and numpy, but not pygame, gymnasium,
# pyzmq or click, and it cannot fetch anything. So, in two steps:
#
#   here:   bash benchmarks/gpu_check.sh prepare      # wheels into .gpu-wheels/ (git-ignored)
#   there:  device run, carry [".gpu-wheels"], command "bash benchmarks/gpu_check.sh run"
#           (timeout_s 540: the steps take at most 450 s; the figures come back under $OUT)
#
# `run` installs the wheels without touching the machine's torch or numpy, then measures, each
# step bounded in time so that one slow step cannot take the rest with it:
#   1. the learner's updates/s on the GPU against a bare torch loop, for both pixel networks
#      (bench learner --device cuda);
#   2. a 20,000-frame pixel train on cuda (the pixels profile, numpy-dqn never: torch-dqn);
#   3. the torch backend's tests on cuda (tests/test_torch_dqn.py, and what every backend must
#      do: tests/test_backends.py, tests/test_targets.py).
set -uo pipefail
cd "$(dirname "$0")/.."
WHEELS=.gpu-wheels

case "${1:-}" in
prepare)
    grep -qx "/$WHEELS/" .git/info/exclude 2>/dev/null || echo "/$WHEELS/" >> .git/info/exclude
    mkdir -p "$WHEELS"
    python -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
        --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 -d "$WHEELS" \
        "pygame==2.6.1" "gymnasium==1.4.0" "pyzmq>=26,<28" "msgpack>=1.0,<2" "click>=8.1,<9" \
        "safetensors>=0.4,<1" cloudpickle farama-notifications typing-extensions
    ls -l "$WHEELS"
    ;;
run)
    OUT=${OUT:-/tmp/gpu-check}
    mkdir -p "$OUT"
    failed=0
    # Only small files come back, whatever stops the script: the run's summary and evaluation.
    trap 'cp "$OUT/pixel-train/learner_summary.json" "$OUT/pixel-train/eval.json" "$OUT" \
          2>/dev/null; rm -rf "$OUT/pixel-train"' EXIT
    export SDL_VIDEODRIVER=dummy SDL_AUDIODRIVER=dummy PYGAME_HIDE_SUPPORT_PROMPT=1
    {
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
        python -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())"
        python -m pip install --quiet --no-index --no-deps --find-links "$WHEELS" \
            pygame gymnasium pyzmq msgpack click safetensors cloudpickle farama-notifications \
            typing-extensions 2>&1 | tail -2
        echo "== 1. bench learner --device cuda"
        timeout 150 python launch.py bench learner --device cuda --repeats 3 || echo "FAILED 1"
        echo "== 2. a 20,000-frame pixel train on cuda"
        timeout 210 python launch.py train --profile pixels --frames 20000 --device cuda \
            --backend torch-dqn --run-dir "$OUT/pixel-train" --no-progress || echo "FAILED 2"
        echo "== 3. tests/test_torch_dqn.py tests/test_backends.py tests/test_targets.py"
        timeout 90 python -m pytest -q -p no:cacheprovider tests/test_torch_dqn.py \
            tests/test_backends.py tests/test_targets.py \
            || echo "FAILED 3"
    } 2>&1 | tee "$OUT/gpu-check.log"
    grep -q "^FAILED" "$OUT/gpu-check.log" && failed=1
    exit $failed
    ;;
*)
    echo "usage: bash benchmarks/gpu_check.sh prepare|run" >&2
    exit 2
    ;;
esac
