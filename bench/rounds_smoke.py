"""Wall time of ``hilobc rounds --scale smoke --rounds 2`` for one base agent, end to end.

Runs the real command in a fresh database (from empty: D_Init collection and pi_0 pretraining
included, unless ``--init-model`` is given), times each phase from the rounds it records, and
writes JSON (``results/rounds_smoke.json``). Target (issue "loop"): <= 15 min on a 2-core CPU.

    python bench/rounds_smoke.py [--agent weak] [--init-model pi0] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="weak")
    ap.add_argument("--supervisor", default="experienced")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--init-model", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results" / "rounds_smoke.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = str(Path(tmp) / "loop.db")
        cmd = [sys.executable, "-m", "hilobc", "rounds", "--agent", args.agent,
               "--supervisor", args.supervisor, "--rounds", str(args.rounds), "--scale", "smoke",
               "--db", db, "--out", str(Path(tmp) / "models"), "--threads", str(args.threads),
               "--json"]  # fmt: skip
        if args.init_model:
            cmd += ["--init-model", args.init_model]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            sys.exit(f"rounds failed ({p.returncode}):\n{p.stderr[-3000:]}")
        rounds = json.loads(p.stdout)
    res = {
        "agent": args.agent,
        "supervisor": args.supervisor,
        "rounds": args.rounds,
        "from_empty": args.init_model is None,
        "init_model": args.init_model,
        "wall_s": round(wall, 1),
        "target_s": 900,
        "met": wall <= 900,
        "summaries": rounds,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"| agent | rounds | from | wall | target |\n| --- | --- | --- | --- | --- |\n"
          f"| {args.agent} | {args.rounds} | {'empty database' if res['from_empty'] else args.init_model} "
          f"| {wall / 60:.1f} min | <= 15 min: {'met' if res['met'] else 'missed'} |")  # fmt: skip
    for r in rounds:
        print(f"round {r['round']}: trigger {r['trigger']}, val DS {r['val_ds']} vs {r['val_ds_opt']}, "
              f"{'promoted' if r['promoted'] else 'kept pi_opt'}")  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
