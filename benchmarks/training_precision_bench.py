"""fp32 against bf16 autocast for one training step (HSMNet.forward + multi-scale smooth-L1 + Adam),
side by side in one process: step time, and loss and gradient of the same batch.

    .venv/bin/python benchmarks/training_precision_bench.py [--ranges 128 256 384 512] [--repeats 3]

Prints a table; the numbers in docs/training.md come from it. Batch 4 of 256x512 random inputs,
channels-last (as hsm_train runs on the CPU), shipped weights, the median of ``--repeats`` steps
after one warm-up step; loss and gradient are compared on the warm-up batch from the same weights.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_network
from hsm_ros.inference.precision import machine_text
from hsm_ros.training.loss import multiscale_loss


def step(network, optimizer, left, right, target, search_range, bf16):
    started = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        predictions = network(left, right, max_disparity=search_range)
    loss, _ = multiscale_loss(predictions, target, max_disparity=search_range)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gradient = torch.cat([p.grad.flatten() for p in network.parameters() if p.grad is not None])
    optimizer.step()
    return time.perf_counter() - started, float(loss.detach()), gradient


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ranges", type=int, nargs="+", default=[128, 256, 384, 512])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    base, _ = load_network(DEFAULT_WEIGHTS)
    base.use_channels_last().train()
    print(f"{machine_text()}, {torch.get_num_threads()} threads, torch {torch.__version__}\n")
    print("| range px | fp32 step s | bf16 step s | speed-up | fp32 loss | bf16 loss | gradient cosine |")
    print("|---|---|---|---|---|---|---|")
    for search_range in args.ranges:
        generator = torch.Generator().manual_seed(search_range)
        left, right = torch.randn(2, 4, 3, 256, 512, generator=generator).unbind(0)
        target = torch.rand(4, 256, 512, generator=generator) * 0.9 * search_range
        results = {}
        for bf16 in (False, True):
            network = copy.deepcopy(base)
            optimizer = torch.optim.Adam(network.parameters(), lr=1e-4)
            _, loss, gradient = step(network, optimizer, left, right, target, search_range, bf16)
            times = [step(network, optimizer, left, right, target, search_range, bf16)[0] for _ in range(args.repeats)]
            results[bf16] = (statistics.median(times), loss, gradient)
        (fp32_s, fp32_loss, fp32_grad), (bf16_s, bf16_loss, bf16_grad) = results[False], results[True]
        cosine = float(torch.nn.functional.cosine_similarity(fp32_grad, bf16_grad, dim=0))
        print(f"| {search_range} | {fp32_s:.2f} | {bf16_s:.2f} | {fp32_s / bf16_s:.2f}x | {fp32_loss:.3f} | "
              f"{bf16_loss:.3f} | {cosine:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
