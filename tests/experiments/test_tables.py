"""The markdown tables have the paper's layout (rows, columns) with the paper's numbers beside ours."""

from __future__ import annotations

from typing import Any

from vectornet.experiments.ablations import TABLE2_CELLS, TABLE3_CELLS
from vectornet.experiments.baselines import SUBSET_VECTORNET
from vectornet.experiments.paper import TABLE1, TABLE2, TABLE3
from vectornet.experiments.tables import cell, table1, table2, table3, table4, table5


def _rows(md: str) -> list[list[str]]:
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert set(lines[1].strip("|").split("|")) == {"---"}
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in [lines[0], *lines[2:]]]


def _metrics(de3: float) -> dict[str, float]:
    return {"DE@1s": 1.0, "DE@2s": 2.0, "DE@3s": de3, "ADE": 1.5, "samples": 10.0}


RESULTS: dict[str, Any] = {
    "argoverse1": {
        "baselines": {
            "methods": {"Constant Velocity (mean over the last 1 s)": _metrics(7.0), "Nearest Neighbor K=1":
                        _metrics(8.0), "LSTM ED": _metrics(5.0)},
            "convnet": [{"name": "R18-k3-c1-r100", "resolution": 100, "kernel": 3, "crop": "1x1",
                         "metrics": _metrics(4.5), "gflops": 0.6}],
        },
        "ablations": {"cells": [{"key": c.key, "metrics": _metrics(3.0 + i)} for i, c in enumerate(TABLE2_CELLS)]},
    },
}


def test_cell_format() -> None:
    assert cell(1.234, 5.0) == "1.23 / 5.00"
    assert cell(None, 5.0) == "— / 5.00"
    assert cell(float("nan"), None) == "— / —"


def test_table1_layout() -> None:
    rows = _rows(table1(RESULTS, ["argoverse1", "waymo"]))
    assert rows[0][:3] == ["Resolution", "Kernel", "Crop"]
    # In-house (Waymo) columns first, then Argoverse, four metrics each, as in the paper.
    assert rows[0][3].startswith("Waymo") and rows[0][7].startswith("Argoverse") and len(rows[0]) == 11
    assert len(rows) == 1 + len(TABLE1)
    assert rows[1][:3] == ["100×100", "3×3", "1×1"]
    assert rows[1][3] == "— / 0.63" and rows[1][9] == "4.50 / 5.19"
    assert rows[6][2] == "traj" and rows[6][9] == "— / 4.49"


def test_table2_layout_and_paper_numbers() -> None:
    rows = _rows(table2(RESULTS, ["argoverse1"]))
    assert rows[0] == ["Context", "Node Compl.", *(f"Argoverse 1 {k}" for k in ("DE@1s", "DE@2s", "DE@3s", "ADE")),
                       "seeds: DE@3s range Argoverse 1"]
    assert [r[:2] for r in rows[1:]] == [["none", "-"], ["map", "no"], ["map + agents", "no"], ["map", "yes"],
                                         ["map + agents", "yes"]]
    for i, (key, paper) in enumerate(TABLE2.items(), start=1):
        assert rows[i][4] == f"{3.0 + i - 1:.2f} / {paper['argoverse1'][2]:.2f}", key


def test_table2_shows_the_mean_and_the_spread_over_seeds() -> None:
    cells = [{"key": TABLE2_CELLS[1].key, "seed": s, "metrics": _metrics(v)} for s, v in ((0, 4.0), (1, 4.5))]
    rows = _rows(table2({"argoverse1": {"ablations": {"cells": cells}}}, ["argoverse1"]))
    assert rows[2][4].startswith("4.25 / ") and rows[2][-1] == "0, 1: 4.00-4.50"
    assert rows[1][4].startswith("— / ") and rows[1][-1] == "-"


def test_table3_layout() -> None:
    rows = _rows(table3(RESULTS, ["argoverse1", "waymo"]))
    assert rows[0][:4] == ["Subgraph depth", "Subgraph width", "Global depth", "Global width"]
    assert [tuple(int(v) for v in r[:4]) for r in rows[1:]] == list(TABLE3)
    # (3, 64, 1, 64) is Table 2's map + agents with node completion: its result shows up here.
    default = next(r for r in rows[1:] if r[:4] == ["3", "64", "1", "64"])
    assert default[4] == "— / 1.00" and default[5] == "7.00 / 3.67"
    assert len(TABLE3_CELLS) == len(rows) - 1


def test_table4_and_table5() -> None:
    flops = {"vectornet": {"gflops_per_target": 0.018, "params": 31360},
             "resnet": [{"name": "R18-k3-c1-r400", "gflops": 10.0, "params_k": 240.0}]}
    rows = _rows(table4(RESULTS, flops, ["argoverse1"]))
    names = [r[0] for r in rows[1:]]
    assert names[0] == "R18-k3-c1-r100" and names[-2:] == ["VectorNet w/o aux.", "VectorNet w aux."]
    traj = rows[names.index("R18-k3-t-r400") + 1]
    assert traj[1] == "10.00G / 10.56G" and traj[2] == "240K / 246K"
    assert rows[-1][1] == "0.018G×n / 0.041G×n" and rows[-1][3] == "7.00 / 3.67"
    rows5 = _rows(table5(RESULTS, "argoverse1"))
    assert rows5[0] == ["Model", "DE@3s (ours / paper)", "ADE (ours / paper)"]
    assert rows5[1][1] == "7.00 / 7.89" and rows5[3][1] == "8.00 / 7.88" and rows5[4][1] == "5.00 / 4.95"
    assert "R18-k3-c1-r100" in rows5[5][0] and rows5[5][1] == "4.50 / 4.49"
    assert rows5[-1][1] == "7.00 / 3.67" and rows5[-2][1] == "5.00 / 3.84"


def test_table5_shows_the_vectornet_trained_on_the_convnets_subset() -> None:
    base = {**RESULTS["argoverse1"]["baselines"], "train_samples": {"R18-k3-c1-r100": 600, SUBSET_VECTORNET: 600}}
    base["methods"] = {**base["methods"], SUBSET_VECTORNET: _metrics(4.2)}
    rows = _rows(table5({"argoverse1": {**RESULTS["argoverse1"], "baselines": base}}, "argoverse1"))
    assert "R18-k3-c1-r100, 600 samples" in rows[5][0]
    assert rows[-1] == ["VectorNet w node compl., on the ConvNet's 600 samples", "4.20 / 3.67", "1.50 / 1.66"]
