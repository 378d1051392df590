"""MOBC speed: act() latency at batch 1 on 1 thread, on three rendered camera views (tiny, resnet18; tiny with a Bayesian
round's uncertainty: the closed-form head estimate the live loop uses, and 4 / 8 / 16
Monte-Carlo draws of the whole adapted posterior), training throughput in
samples/s on 2 threads (forward + backward + AdamW step on random batches at the model's input
size), parameter counts, the dataset reader's throughput, and the wall time of one smoke-scale
training round (``hilobc train --scale smoke``, end to end: D_EH index, split, 4 epochs,
validation, checkpoint) on a database of ``--frames`` (50K) frames. Prints a table and writes
results/mobc_speed.json.

The round needs a database with that many expert frames: ``--round-db`` (default
data/bench50k.db) is filled by collecting expert drives of the seed-1 full suite, a few long
routes at a time, until it holds enough (about 15 minutes on 2 cores, once; reused after).

Run: .venv/bin/python bench/mobc_speed.py [--round-db URL] [--frames 50000] [--no-round]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from trainer.model import Mobc, MobcConfig, parameter_count
from trainer.policy import MobcPolicy


def rendered_views() -> tuple[np.ndarray, ...]:
    """The three cameras' first frame of a validation route (s4/tiny-00), BGR as rendered:
    act() JPEG-encodes its views as the recorder does (trainer.processor), and a rendered
    scene encodes in a fraction of the time random pixels would."""
    import gymnasium

    import sim.envs  # noqa: F401  (registers hilobc/Drive-v0)
    from sim.vocab import VIEWS

    env = gymnasium.make("hilobc/Drive-v0", route="s4/tiny-00", seed=4, cameras=True)
    obs, _ = env.reset(seed=4)
    env.close()
    return tuple(obs[v][..., ::-1].copy() for v in VIEWS)


def act_latency(
    backbone: str, n: int = 200, mc_samples: int = 0, covariance: bool = False
) -> list[float]:
    """act() latency; ``mc_samples`` > 0 attaches a posterior (a Bayesian round's) so each
    step also computes the Monte-Carlo uncertainty with that many draws (1: the closed-form
    head estimate, with the head's full covariance when ``covariance``)."""
    torch.set_num_threads(1)
    m = Mobc(MobcConfig(backbone=backbone)).eval()
    if mc_samples:
        from trainer.bayes import adapted_names

        params = dict(m.named_parameters())
        m.posterior_std = {k: torch.full_like(params[k], 0.02) for k in adapted_names(m)}
        if covariance:
            d = m.head_act.weight.shape[1] + 1
            m.head_covariance = torch.eye(d).expand(3, d, d).contiguous() * 0.02**2
    p = MobcPolicy(m, mc_samples=mc_samples if mc_samples > 1 else 0)
    views = rendered_views()
    motion = np.zeros(12, np.float32)
    for _ in range(10):
        p.act_arrays(views, motion, np.zeros(8, np.float32))
    out = []
    for _ in range(n):
        t = time.perf_counter()
        p.act_arrays(views, motion, np.zeros(8, np.float32))
        out.append(time.perf_counter() - t)
    return out


def train_throughput(batch: int = 32, steps: int = 10, amp: bool = False) -> float:
    """Samples/s of forward + backward + AdamW on random batches; ``amp``: bf16 autocast and
    channels-last, as ``train_round`` runs where the CPU has native bf16."""
    torch.set_num_threads(2)
    m = Mobc(MobcConfig()).train()
    if amp:
        m = m.to(memory_format=torch.channels_last)
    h, w = m.cfg.image_hw
    opt = torch.optim.AdamW(m.parameters(), lr=7.5e-4)
    b = {
        "images": torch.randint(0, 256, (batch, 4, 3, 3, h, w), dtype=torch.uint8),
        "motion": torch.randn(batch, 4, 12),
        "action": torch.rand(batch, 3),
        "brake": torch.zeros(batch),
        "intervention": torch.zeros(batch),
        "targets": torch.randn(batch, 8),
    }

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            loss, _ = m(b)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return batch * steps / (time.perf_counter() - t)


def _expert_frames(url: str) -> int:
    from storage.datasets import d_init
    from storage.schema import open_database

    return len(d_init(open_database(url)))


def ensure_round_db(url: str, frames: int) -> int:
    """Collect expert drives (seed-1 full suite, 4 routes at a time) until ``frames``."""
    from hilobc.cli import main as cli
    from sim.road.routes import suite_ids

    have = _expert_frames(url)
    ids = suite_ids(seed=1)
    done = 0
    while have < frames and done < len(ids):
        batch = ids[done : done + 4]
        done += 4
        print(f"round db has {have} expert frames < {frames}: collecting {', '.join(batch)}")
        code = 0
        try:
            cli(["collect", "--suite", ",".join(batch), "--agent", "expert", "--db", url])
        except SystemExit as e:
            code = e.code
        if code:
            sys.exit(f"collect failed ({code})")
        have = _expert_frames(url)
    return have


def reader_throughput(url: str, n: int = 600) -> float:
    """Samples/s of FrameWindowDataset at the model's input size, random batches of 16."""
    from storage.datasets import d_init, refs_of
    from storage.schema import open_database
    from trainer.dataset import FrameWindowDataset

    refs = refs_of(d_init(open_database(url)))
    ds = FrameWindowDataset(url, refs, window=4, image_hw=MobcConfig().image_hw)
    idx = np.random.default_rng(0).choice(len(refs), size=n, replace=False).tolist()
    t = time.perf_counter()
    for k in range(0, n, 16):
        ds.__getitems__(idx[k : k + 16])
    return n / (time.perf_counter() - t)


def round_time(url: str, frames: int) -> dict:
    from workflow.training import run_training

    # The round is registered in the database as a candidate like any other, so its
    # checkpoint is kept (results/bench-models), never left pointing at a deleted file.
    t = time.perf_counter()
    res = run_training(
        url, scale="smoke", out_dir="results/bench-models", max_frames=frames, progress=True
    )
    wall = time.perf_counter() - t
    last = res["history"][-1]
    return {
        "frames": frames,
        "wall_s": round(wall, 1),
        "epochs": len(res["history"]),
        "final_loss": round(last["loss"], 4),
        "val_action_error": round(last["val_action_error"], 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-db", default="sqlite:///data/bench50k.db")
    ap.add_argument("--frames", type=int, default=50_000)
    ap.add_argument("--no-round", action="store_true", help="skip the 50K-frame round")
    args = ap.parse_args()
    rows = {}
    print(f"{'backbone':<10} {'params':>10} {'act p50 ms':>11} {'act p95 ms':>11}")
    for bb in ("tiny", "resnet18"):
        lat = act_latency(bb, 200 if bb == "tiny" else 60)
        p50, p95 = statistics.median(lat) * 1e3, float(np.percentile(lat, 95) * 1e3)
        params = parameter_count(Mobc(MobcConfig(backbone=bb)))
        rows[bb] = {"params": params, "act_p50_ms": round(p50, 2), "act_p95_ms": round(p95, 2)}
        print(f"{bb:<10} {params:>10} {p50:>11.2f} {p95:>11.2f}")
    # The Bayesian round's uncertainty: the closed-form head estimate with the head's
    # covariance (what the live loop runs: mc_samples=1 means "a posterior, no draws"), with
    # the mean-field spreads only, and k full-posterior draws per step.
    for k, cov in ((1, True), (1, False), (4, False), (8, False), (16, False)):
        lat = act_latency("tiny", 200, mc_samples=k, covariance=cov)
        p50, p95 = statistics.median(lat) * 1e3, float(np.percentile(lat, 95) * 1e3)
        name = ("tiny+unc(head cov)" if cov else "tiny+unc(head)") if k == 1 else f"tiny+unc(mc{k})"
        rows[name] = {"act_p50_ms": round(p50, 2), "act_p95_ms": round(p95, 2)}
        print(f"{name:<15} {'':>5} {p50:>11.2f} {p95:>11.2f}")
    from trainer.train import amp_enabled

    tput = train_throughput()
    print(f"training throughput (tiny, batch 32, window 4, 2 threads, fp32): {tput:.1f} samples/s")
    result = {"bench": "mobc_speed", "backbones": rows, "train_samples_per_s": round(tput, 1)}
    if amp_enabled(torch.device("cpu")):
        t16 = train_throughput(amp=True)
        print(f"training throughput (same, bf16 autocast + channels-last): {t16:.1f} samples/s")
        result["train_samples_per_s_bf16"] = round(t16, 1)
    if not args.no_round:
        have = ensure_round_db(args.round_db, args.frames)
        if have < args.frames:
            sys.exit(f"only {have} expert frames could be collected (< {args.frames})")
        rd = reader_throughput(args.round_db)
        print(f"dataset reader (window 4, {MobcConfig().image_hw}, 1 process): {rd:.0f} samples/s")
        rt = round_time(args.round_db, args.frames)
        print(
            f"smoke round on {rt['frames']} frames: {rt['wall_s']:.0f} s "
            f"({rt['wall_s'] / 60:.1f} min; goal <= 10 min), final loss {rt['final_loss']}"
        )
        result |= {"reader_samples_per_s": round(rd, 1), "smoke_round": rt}
    out = Path("results/mobc_speed.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
