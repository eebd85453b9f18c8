#!/usr/bin/env bash
# The GPU check on one CUDA GPU (<= 8 min): table on stdout, JSON in gpu_check.json; arguments go to check.py.
cd "$(dirname "$0")/../.." && exec env PYTHONPATH="src${PYTHONPATH:+:$PYTHONPATH}" "${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}" benchmarks/gpu/check.py "$@"
