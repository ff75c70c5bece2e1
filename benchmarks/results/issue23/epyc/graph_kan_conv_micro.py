"""GraphKANConv(F, F) fwd+bwd on a 16-joint chain skeleton, x of shape [B, 16, F], one
thread, median of 15 samples of 20 calls (issue 23 rerun, 2026-12-24)::

    PYTHONPATH=<tree> python graph_kan_conv_micro.py 64 240   # in each tree, alternated
"""

import statistics
import sys
import time

import torch

from graphkan.nn import GraphKANConv


def main(batch: int, features: int, joints: int = 16) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    src = torch.arange(joints - 1)
    edges = torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])
    x = torch.randn(batch, joints, features, requires_grad=True)
    conv = GraphKANConv(features, features)
    grad = torch.randn(batch, joints, features)

    def step() -> None:
        conv(x, edges).backward(grad)

    step()
    samples = []
    for _ in range(15):
        start = time.perf_counter()
        for _ in range(20):
            step()
        samples.append((time.perf_counter() - start) / 20 * 1e3)
    print(f"GraphKANConv({features},{features}) B={batch} fwd+bwd "
          f"{statistics.median(samples):.3f} ms")  # fmt: skip


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
