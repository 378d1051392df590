"""MOBC's view processing in training and in serving, measured (issue "house").

Training reads the stored views (JPEG, quality 85) through ``trainer.processor.ViewProcessor``
(libjpeg's half-scale decode); serving passes the raw render through the same processor
(``from_render``: the recorder's JPEG encoding, then the same decode). On rendered frames of
validation routes (the seed-4 suite; never the evaluation suite), driven by a model through the
serving path, this checks that the served input equals the training input pixel for pixel, times
the processor, and measures what the old serving path (area-resizing the raw render, before the
processor) differed by: pixels, and the model's P_to, steer, throttle and brake.

    python bench/processor_skew.py [--model pi0] [--routes s4/tiny-00,s4/short-00] [--frames 300]

Prints a table and writes ``results/processor_skew.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pi0", help="a model spec (default: the shipped pi_0)")
    ap.add_argument("--routes", default="s4/tiny-00,s4/short-00")
    ap.add_argument("--frames", type=int, default=300, help="frames per route at most")
    ap.add_argument("--out", default="results/processor_skew.json")
    args = ap.parse_args()

    import cv2
    import gymnasium
    import torch

    import sim.envs  # noqa: F401  (registers hilobc/Drive-v0)
    from sim.vocab import VIEWS
    from storage.images import DEFAULT_QUALITY, encode_jpeg
    from trainer.agent import load_policy, resolve_model
    from trainer.processor import ViewProcessor

    torch.set_num_threads(1)
    ref = resolve_model(args.model)
    serve, old = load_policy(ref), load_policy(ref)  # the same weights, two histories
    hw = serve.model.cfg.image_hw
    train_proc = ViewProcessor(hw)  # the dataset's, reading what the recorder stored
    pix, pix_train, d_pto, d_steer, d_thr, d_brk, pto, ms = ([] for _ in range(8))
    brake_flip = 0
    n = 0
    t0 = time.perf_counter()
    for route in args.routes.split(","):
        env = gymnasium.make("hilobc/Drive-v0", route=route, seed=4, cameras=True)
        obs, _ = env.reset(seed=4)
        serve.reset()
        old.reset()
        for _ in range(args.frames):
            raw = tuple(obs[v][..., ::-1].copy() for v in VIEWS)  # BGR, as rendered
            t1 = time.perf_counter()
            x_s = serve.processor.from_render(raw)
            ms.append(1e3 * (time.perf_counter() - t1))
            x_t = train_proc.from_stored([encode_jpeg(v, DEFAULT_QUALITY) for v in raw])
            x_o = np.stack([cv2.resize(v, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
                            for v in raw])[..., ::-1]  # fmt: skip
            a_s, p_s, _ = serve.act_input(x_s, obs["motion"], obs["targets"])
            a_o, p_o, _ = old.act_input(np.ascontiguousarray(x_o), obs["motion"], obs["targets"])
            pix_train.append(float(np.abs(x_s.astype(np.int16) - x_t).mean()))
            pix.append(float(np.abs(x_s.astype(np.int16) - x_o).mean()))
            d_pto.append(abs(p_s - p_o))
            pto.append(p_s)
            d_steer.append(abs(a_s.steer - a_o.steer))
            d_thr.append(abs(a_s.throttle - a_o.throttle))
            d_brk.append(abs(a_s.brake - a_o.brake))
            brake_flip += (a_s.brake > 0) != (a_o.brake > 0)
            n += 1
            obs, _, term, trunc, _ = env.step(np.array([a_s.steer, a_s.throttle, a_s.brake],
                                                       np.float32))  # fmt: skip
            if term or trunc:
                break
        env.close()
    res = {
        "model": args.model, "routes": args.routes.split(","), "frames": n,
        "input_hw": list(hw), "jpeg_quality": DEFAULT_QUALITY,
        "serve_vs_train_pixel_abs_diff_max": max(pix_train),
        "processor_ms_mean": round(statistics.fmean(ms), 3),
        "processor_ms_p95": round(_pct(ms, 95), 3),
        "old_serving_path": "area-resized raw render (before trainer.processor)",
        "pixel_abs_diff_mean": round(statistics.fmean(pix), 3),
        "pixel_abs_diff_p95": round(_pct(pix, 95), 3),
        "p_to_mean": round(statistics.fmean(pto), 4),
        "p_to_abs_diff_mean": round(statistics.fmean(d_pto), 4),
        "p_to_abs_diff_p95": round(_pct(d_pto, 95), 4),
        "p_to_abs_diff_max": round(max(d_pto), 4),
        "steer_abs_diff_mean": round(statistics.fmean(d_steer), 4),
        "steer_abs_diff_p95": round(_pct(d_steer, 95), 4),
        "throttle_abs_diff_mean": round(statistics.fmean(d_thr), 4),
        "brake_abs_diff_mean": round(statistics.fmean(d_brk), 4),
        "brake_decision_disagreement": round(brake_flip / max(n, 1), 4),
        "seconds": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    print(f"{n} frames of {args.routes}, model {args.model}, input {hw[0]}x{hw[1]}")
    print(f"served input vs training input: max |pixel| difference {max(pix_train):.0f} "
          f"(0 = identical); processor {res['processor_ms_mean']:.2f} ms a frame "
          f"(p95 {res['processor_ms_p95']:.2f})")  # fmt: skip
    print("what the old serving path (area-resized render) differed by:")
    print(f"{'figure':<34} {'mean':>8} {'p95':>8} {'max':>8}")
    print(f"{'|pixel| (0-255), served vs old':<34} {res['pixel_abs_diff_mean']:>8.3f} "
          f"{res['pixel_abs_diff_p95']:>8.3f} {max(pix):>8.3f}")  # fmt: skip
    for k, xs in (("P_to", d_pto), ("steer", d_steer), ("throttle", d_thr), ("brake", d_brk)):
        print(f"{'|' + k + '| served vs old':<34} {statistics.fmean(xs):>8.4f} "
              f"{_pct(xs, 95):>8.4f} {max(xs):>8.4f}")  # fmt: skip
    print(f"brake decision differs on {100 * res['brake_decision_disagreement']:.1f} % of frames; "
          f"mean P_to (served) {res['p_to_mean']:.4f}")  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
