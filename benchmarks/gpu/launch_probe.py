"""``accelerate launch ... benchmarks/gpu/launch_probe.py REPORT.json stage2 --config ...``: ``python -m
svll.train`` as launched, then what accelerate actually ran it as (distributed type, processes, device),
written to REPORT.json — so the GPU check can tell an FSDP run from one accelerate quietly ran as DDP."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    from accelerate.state import AcceleratorState

    from svll.train import main as train_main

    rc = train_main(argv[1:])
    state = AcceleratorState()  # as the trainer's Accelerator set it up
    report = {"rc": rc, "distributed_type": str(state.distributed_type).split(".")[-1],
              "num_processes": state.num_processes, "device": str(state.device)}
    Path(argv[0]).write_text(json.dumps(report) + "\n")
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
