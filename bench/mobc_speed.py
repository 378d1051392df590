"""MOBC speed: act() latency at batch 1 on 1 thread (tiny, resnet18), training throughput in
samples/s on 2 threads (forward + backward + AdamW step on random batches of the default input
size), and parameter counts. Prints a table and writes results/mobc_speed.json.

Not yet measured here: the time of a smoke-scale training round on 50K frames (needs
``train_round``, the next part of the mobc issue).

Run: .venv/bin/python bench/mobc_speed.py
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from trainer.model import Mobc, MobcConfig, parameter_count
from trainer.policy import MobcPolicy


def act_latency(backbone: str, n: int = 200) -> list[float]:
    torch.set_num_threads(1)
    m = Mobc(MobcConfig(backbone=backbone)).eval()
    p = MobcPolicy(m, threads=1)
    rng = np.random.default_rng(0)
    views = tuple(rng.integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3))
    motion = np.zeros(12, np.float32)
    for _ in range(10):
        p.act_arrays(views, motion)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        p.act_arrays(views, motion)
        out.append(time.perf_counter() - t)
    return out


def train_throughput(batch: int = 32, steps: int = 10) -> float:
    torch.set_num_threads(2)
    m = Mobc(MobcConfig()).train()
    opt = torch.optim.AdamW(m.parameters(), lr=7.5e-4)
    b = {
        "images": torch.rand(batch, 4, 3, 3, 144, 256),
        "motion": torch.randn(batch, 4, 12),
        "action": torch.rand(batch, 3),
        "brake": torch.zeros(batch),
        "intervention": torch.zeros(batch),
    }
    loss, _ = m(b)
    loss.backward()
    t = time.perf_counter()
    for _ in range(steps):
        loss, _ = m(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return batch * steps / (time.perf_counter() - t)


def main() -> None:
    rows = {}
    print(f"{'backbone':<10} {'params':>10} {'act p50 ms':>11} {'act p95 ms':>11}")
    for bb in ("tiny", "resnet18"):
        lat = act_latency(bb, 200 if bb == "tiny" else 60)
        p50, p95 = statistics.median(lat) * 1e3, float(np.percentile(lat, 95) * 1e3)
        params = parameter_count(Mobc(MobcConfig(backbone=bb)))
        rows[bb] = {"params": params, "act_p50_ms": round(p50, 2), "act_p95_ms": round(p95, 2)}
        print(f"{bb:<10} {params:>10} {p50:>11.2f} {p95:>11.2f}")
    tput = train_throughput()
    print(f"training throughput (tiny, batch 32, window 4, 2 threads): {tput:.1f} samples/s")
    out = Path("results/mobc_speed.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"bench": "mobc_speed", "backbones": rows, "train_samples_per_s": round(tput, 1)},
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
