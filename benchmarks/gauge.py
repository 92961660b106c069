"""A gauge of this machine's speed at the moment: a bare eager MLP + Adam step of the run's network size (one
thread, Python-bound) and ten 256 x 128 x 128 products (MKL-bound), each the median of 15 bursts of 100.

    python benchmarks/gauge.py      # T=2 for two threads

The two move apart: the same minute can be fast for one and slow for the other (``graph_alone_*.log``).
"""

import os
import statistics
import time

import torch

torch.set_num_threads(int(os.environ.get("T", "1")))
torch.manual_seed(0)
net = torch.nn.Sequential(torch.nn.Linear(4, 128), torch.nn.Softsign(), torch.nn.Linear(128, 128),
                          torch.nn.Softsign(), torch.nn.Linear(128, 5))
opt = torch.optim.Adam(net.parameters(), lr=1e-4)
x, y = torch.randn(256, 4), torch.randn(256, 5)
a, b = torch.randn(256, 128), torch.randn(128, 128)


def step() -> None:
    opt.zero_grad(set_to_none=True)
    (net(x) - y).square().mean().backward()
    opt.step()


def mm() -> None:
    for _ in range(10):
        torch.mm(a, b)


for f in (step, mm):
    for _ in range(50):
        f()
    times = []
    for _ in range(15):
        t = time.perf_counter()
        for _ in range(100):
            f()
        times.append((time.perf_counter() - t) / 100)
    print(f"{f.__name__}: median {statistics.median(times) * 1e3:.3f} ms (min {min(times) * 1e3:.3f})"
          + (" per 10 mm" if f is mm else ""))
print("load", os.getloadavg())
