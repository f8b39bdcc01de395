"""One rank of the 2-process DDP test (launched by torch.distributed.run from test_distributed.py)."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import torch

# Run as a script, this folder is on sys.path, so the test helpers import directly.
from conftest import TINY_VECTORIZE, tiny_config
from vectornet.train.data import synthetic_store
from vectornet.train.trainer import train


def main(out: Path) -> None:
    torch.set_num_threads(1)
    result = train(tiny_config(epochs=2), out / "run", train_store=synthetic_store(6, 0, TINY_VECTORIZE),
                   val_store=synthetic_store(2, 1, TINY_VECTORIZE))
    digest = hashlib.sha256()
    for value in result.model.state_dict().values():
        digest.update(value.detach().cpu().numpy().tobytes())
    report = {"rank": int(os.environ["RANK"]), "world_size": int(os.environ["WORLD_SIZE"]),
              "weights": digest.hexdigest(), "history": result.history}
    (out / f"rank{os.environ['RANK']}.json").write_text(json.dumps(report))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
