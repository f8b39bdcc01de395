from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

WORKER = Path(__file__).with_name("ddp_worker.py")


def test_two_process_gloo_run(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(WORKER), str(tmp_path)]
    # A guard against a hang, not a speed check: the run takes about 10 s, and over 120 s once on a throttled
    # machine beside the other pytest worker.
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["world_size"] for r in reports] == [2, 2]
    # DDP keeps the replicas identical, and validation metrics are all-reduced, so the ranks agree.
    assert reports[0]["weights"] == reports[1]["weights"]
    val0 = [{k: v for k, v in h.items() if k.startswith("val_")} for h in reports[0]["history"]]
    val1 = [{k: v for k, v in h.items() if k.startswith("val_")} for h in reports[1]["history"]]
    assert val0 == val1 and val0[0]["val_samples"] > 0
    # Only rank 0 writes, and its checkpoint holds the same weights.
    run = tmp_path / "run"
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "config.json", "config.yaml", "last.pt",
                                                      "metrics.csv"]
    digest = hashlib.sha256()
    for value in torch.load(run / "last.pt", weights_only=True)["model"].values():
        digest.update(value.numpy().tobytes())
    assert digest.hexdigest() == reports[0]["weights"]
