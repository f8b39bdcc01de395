"""Model speed on the paper's average scene (17 map + 59 agent polylines, 795 vectors) at batch 64.

Measures, in one run: training throughput (forward + backward + Adam step, node completion on, targets/s),
batched inference throughput (torch.inference_mode, targets/s), batch-1 latency (median ms), peak RSS, FLOPs per
target (torch.utils.flop_counter: a multiply-add is 2 FLOPs; only matmuls are counted), and the machine's matmul
GFLOP/s (a large torch.mm) to say how far inference is from the FLOP limit. Every figure is the median over
repeats. Writes benchmarks/results/model_speed.json and .md.

Reference (the closest public reproduction, same 2-core machine, same scene, batch 64): 216 targets/s training,
~900 targets/s inference, 2.6 ms batch-1 latency.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import torch
from torch.utils.flop_counter import FlopCounterMode

from vectornet.data.paper_scene import paper_average_sample
from vectornet.data.sample import Batch, collate
from vectornet.losses import vectornet_loss
from vectornet.model import ModelConfig, VectorNet, count_parameters

RESULTS: Final = Path(__file__).resolve().parent / "results"
REFERENCE: Final = {"train_targets_per_s": 216.0, "inference_targets_per_s": 900.0, "batch1_latency_ms": 2.6}
GOAL: Final = {"train_targets_per_s": 650.0, "inference_targets_per_s": 2700.0, "batch1_latency_ms": 0.87}
PAPER_GFLOPS_PER_TARGET: Final = 0.041


def median_seconds(step: Callable[[], object], repeats: int, inner: int, warmup: int) -> float:
    """Median over ``repeats`` of the mean time of ``inner`` back-to-back calls."""
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            step()
        times.append((time.perf_counter() - start) / inner)
    return statistics.median(times)


def train_step(model: VectorNet, batch: Batch, generator: torch.Generator) -> Callable[[], object]:
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step() -> object:
        pred = model(batch, model.sample_node_mask(batch, generator))
        loss = vectornet_loss(pred, batch).total
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss

    return step


def inference_step(model: VectorNet, batch: Batch, bf16: bool = False) -> Callable[[], object]:
    def step() -> object:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return model(batch)

    return step


def flops_per_target(model: VectorNet, batch: Batch) -> int:
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(batch)
    return counter.get_total_flops() // batch.num_scenes


def matmul_gflops(size: int, repeats: int) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    seconds = median_seconds(lambda: torch.mm(a, b), repeats, inner=3, warmup=2)
    return 2.0 * size**3 / seconds / 1e9


def measure(args: argparse.Namespace, threads: int, batch: Batch, single: Batch) -> dict[str, float]:
    """Every timed figure with ``threads`` intra-op threads (a fresh model, same seed)."""
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    model = VectorNet(ModelConfig())
    if args.compile:
        model = torch.compile(model, dynamic=True)  # type: ignore[assignment]
    generator = torch.Generator().manual_seed(0)
    model.train()
    train_s = median_seconds(train_step(model, batch, generator), args.repeats, args.inner, args.warmup)
    model.eval()
    infer_s = median_seconds(inference_step(model, batch), args.repeats, args.inner * 4, args.warmup)
    latency_s = median_seconds(inference_step(model, single), args.repeats, args.inner * 20, args.warmup * 10)
    # `vectornet evaluate/predict --precision bf16`: the same model under bfloat16 autocast.
    infer_bf16_s = median_seconds(inference_step(model, batch, bf16=True), args.repeats, args.inner * 4, args.warmup)
    latency_bf16_s = median_seconds(inference_step(model, single, bf16=True), args.repeats, args.inner * 20,
                                    args.warmup * 10)
    flops = flops_per_target(model, batch)
    peak = matmul_gflops(args.matmul_size, args.repeats)
    infer_gflops = flops * batch.num_scenes / infer_s / 1e9
    return {
        "train_targets_per_s": batch.num_scenes / train_s,
        "inference_targets_per_s": batch.num_scenes / infer_s,
        "batch1_latency_ms": latency_s * 1e3,
        "inference_bf16_targets_per_s": batch.num_scenes / infer_bf16_s,
        "batch1_latency_bf16_ms": latency_bf16_s * 1e3,
        "inference_gflops_per_s": infer_gflops,
        "machine_matmul_gflops_per_s": peak,
        "inference_fraction_of_matmul_peak": infer_gflops / peak,
    }


def pooling_ms(batch: Batch, hidden: int, repeats: int) -> dict[str, float]:
    """Forward time of the per-polyline max-pool on ``[sum V, hidden]``: scatter_reduce vs segment_reduce."""
    nodes = torch.rand(batch.vectors.shape[0], hidden)
    index = batch.vector_polyline.unsqueeze(1).expand_as(nodes)
    lengths = torch.bincount(batch.vector_polyline, minlength=batch.num_polylines)
    out = nodes.new_zeros(batch.num_polylines, hidden)
    candidates: dict[str, Callable[[], object]] = {
        "scatter_reduce_amax": lambda: out.scatter_reduce(0, index, nodes, "amax", include_self=False),
        "segment_reduce_max": lambda: torch.segment_reduce(nodes, "max", lengths=lengths),
    }
    return {name: 1e3 * median_seconds(f, repeats, inner=10, warmup=3) for name, f in candidates.items()}


def run(args: argparse.Namespace) -> dict[str, Any]:
    load_before = os.getloadavg()
    samples = [paper_average_sample(seed) for seed in range(args.batch)]
    batch, single = collate(samples), collate(samples[:1])
    by_threads = {str(t): measure(args, t, batch, single) for t in args.threads}
    torch.set_num_threads(1)
    best = {
        "train_targets_per_s": max(r["train_targets_per_s"] for r in by_threads.values()),
        "inference_targets_per_s": max(r["inference_targets_per_s"] for r in by_threads.values()),
        "batch1_latency_ms": min(r["batch1_latency_ms"] for r in by_threads.values()),
    }
    model = VectorNet(ModelConfig()).eval()
    return {
        **best,
        "by_threads": by_threads,
        "max_pool_forward_ms_1_thread": pooling_ms(batch, ModelConfig().hidden, args.repeats),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "flops_per_target": flops_per_target(model, batch),
        "flops_per_target_batch1": flops_per_target(model, single),
        "paper_flops_per_target": PAPER_GFLOPS_PER_TARGET * 1e9,
        "parameters_excluding_decoder": count_parameters(model),
        "reference": REFERENCE,
        "goal": GOAL,
        "setup": {
            "batch": args.batch, "threads": args.threads, "repeats": args.repeats, "inner": args.inner,
            "compile": args.compile, "torch": torch.__version__, "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "load_average_before": load_before, "load_average_after": os.getloadavg(),
            "scene": "paper_average_sample: 17 map polylines / 205 vectors, 59 agent polylines / 590 vectors",
        },
    }


def markdown(result: dict[str, Any]) -> str:
    rows = [
        ("training (targets/s)", "train_targets_per_s", "{:.0f}"),
        ("inference (targets/s)", "inference_targets_per_s", "{:.0f}"),
        ("batch-1 latency (ms)", "batch1_latency_ms", "{:.3f}"),
    ]
    lines = [
        "# Model speed (paper average scene, batch 64)", "",
        "Best over the thread counts tried (per-thread figures in model_speed.json).", "",
        "| figure | ours | reference | goal (3x) | vs reference |", "|---|---|---|---|---|",
    ]
    for label, key, fmt in rows:
        ours, ref = result[key], REFERENCE[key]
        speedup = ref / ours if key == "batch1_latency_ms" else ours / ref
        lines.append(f"| {label} | {fmt.format(ours)} | {ref:g} | {GOAL[key]:g} | {speedup:.1f}x |")
    setup = result["setup"]
    lines += ["", "| threads | train targets/s | inference targets/s | batch-1 ms | inference % of matmul peak "
              "| bf16 inference targets/s | bf16 batch-1 ms |", "|---|---|---|---|---|---|---|"]
    for threads, r in result["by_threads"].items():
        lines.append(
            f"| {threads} | {r['train_targets_per_s']:.0f} | {r['inference_targets_per_s']:.0f} | "
            f"{r['batch1_latency_ms']:.3f} | {100 * r['inference_fraction_of_matmul_peak']:.1f}% "
            f"(of {r['machine_matmul_gflops_per_s']:.1f} GFLOP/s) | {r['inference_bf16_targets_per_s']:.0f} | "
            f"{r['batch1_latency_bf16_ms']:.3f} |"
        )
    lines += [
        "",
        f"- FLOPs per target (matmuls, 2 per multiply-add): {result['flops_per_target'] / 1e6:.1f} M "
        f"(paper: {PAPER_GFLOPS_PER_TARGET * 1e3:.0f} M)",
        "- max-pool forward (ms, 1 thread): "
        + ", ".join(f"{k} {v:.2f}" for k, v in result["max_pool_forward_ms_1_thread"].items()),
        f"- peak RSS {result['peak_rss_mib']:.0f} MiB; parameters (decoders excluded) "
        f"{result['parameters_excluding_decoder']:,}",
        f"- threads {setup['threads']}, torch {setup['torch']}, compile={setup['compile']}, medians of "
        f"{setup['repeats']} repeats; load average before/after {setup['load_average_before'][0]:.2f} / "
        f"{setup['load_average_after'][0]:.2f} (the machine is shared: other jobs slow every figure)",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument(
        "--threads", type=lambda text: [int(t) for t in text.split(",")], default=[1, os.cpu_count() or 1],
        help="comma-separated intra-op thread counts to measure (default: 1 and all cores)",
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--inner", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--matmul-size", type=int, default=2048)
    parser.add_argument("--compile", action="store_true", help="also wrap the model in torch.compile")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    result = run(args)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "model_speed.json").write_text(json.dumps(result, indent=2) + "\n")
    summary = markdown(result)
    (args.output / "model_speed.md").write_text(summary)
    print(summary)


if __name__ == "__main__":
    main()
