"""SpectralModulation (method dense and auto) fwd and fwd+bwd on a 16-joint chain, x of
shape [B, 16, 240], one thread, µs, median of 15 samples (issue 23 rerun, 2026-12-24)::

    PYTHONPATH=<tree> python propagation_micro.py 64   # in each tree, alternated
"""

import statistics
import sys
import time

import torch

from graphkan.nn import SpectralModulation


def main(batch: int, joints: int = 16, features: int = 240) -> None:
    torch.set_num_threads(1)
    src = torch.arange(joints - 1)
    edges = torch.stack([torch.cat([src, src + 1]), torch.cat([src + 1, src])])
    x = torch.randn(batch, joints, features, requires_grad=True)
    grad = torch.randn(batch, joints, features)
    calls = 100 if batch <= 64 else 10
    out = []
    for method in ("dense", "auto"):
        module = SpectralModulation(s=0.2, method=method)

        def forward_backward(module: SpectralModulation = module) -> None:
            module(x, edges).backward(grad)

        def forward(module: SpectralModulation = module) -> None:
            with torch.no_grad():
                module(x, edges)

        for name, fn in (("fwd", forward), ("fwdbwd", forward_backward)):
            fn()
            samples = []
            for _ in range(15):
                start = time.perf_counter()
                for _ in range(calls):
                    fn()
                samples.append((time.perf_counter() - start) / calls * 1e6)
            out.append(f"{method} {name} {statistics.median(samples):.1f}")
    print(" | ".join(out))


if __name__ == "__main__":
    main(int(sys.argv[1]))
