"""Retrieved experience on the fidelity benchmark: several predictor settings on the same starts.

Each ``--variant LABEL=NAME`` or ``LABEL=NAME:JSON`` is a predictor of
:func:`fwm_gym.experiments.evaluate.resolve_predictor` with those keyword arguments; every
variant imagines the same recorded starts (:mod:`fwm_gym.experiments.fidelity_starts`, seed
20000 unless ``--seed``) open loop, and the table gives each one's mean L2 error and paired
ratio to the best trivial predictor at the horizons ``--ks`` up to ``--k``, the
safety AUROC at ``--k``, and its p50 / p95 seconds per step (``--json``: every row). The LLM
variants share one loaded model (each its own predictor). Example::

    nice -n 10 python benchmarks/bench_experience.py --world cartpole --starts 30 --k 10 \\
        --variant 'knn=knn:data/cartpole' \\
        --variant 'llm-sv=llm-smooth-velocity' \\
        --variant 'llm-sv+exp=llm-smooth-velocity:{"experience": "data/cartpole"}'
"""

from __future__ import annotations

import argparse
import json
import time

from fwm_gym.experiments.evaluate import resolve_predictor
from fwm_gym.experiments.fidelity import TRIVIAL, open_loop, report_ks, score
from fwm_gym.experiments.fidelity_starts import FIDELITY_SEED, record_starts


def _variant(text: str) -> tuple[str, str, dict]:
    label, _, rest = text.partition("=")
    name, sep, kwargs = rest.partition(":{")
    return label, name, json.loads("{" + kwargs) if sep else {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="cartpole")
    ap.add_argument("--policies", default="random,controller")
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--m", type=int, default=4)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=FIDELITY_SEED)
    ap.add_argument("--cache", default="/tmp/fwm_fidelity_cache")
    ap.add_argument("--variant", action="append", default=[], help="LABEL=NAME or LABEL=NAME:JSON")
    ap.add_argument("--ks", default="1,10,30", help="horizons in the printed table (those up to --k, and --k)")
    ap.add_argument("--json", default=None, help="also write every variant's report rows (all k) to this file")
    args = ap.parse_args()
    variants = [("linear-fit", "linear-fit", {})] + [_variant(v) for v in args.variant]
    ks = sorted({k for k in report_ks(args.k) if str(k) in args.ks.split(",")} | {args.k})
    out: list[dict] = []
    for policy in args.policies.split(","):
        starts = record_starts(args.world, policy, args.starts, args.m, args.k, args.seed, args.cache)
        print(f"\n{args.world}/{policy}: {len(starts.starts)} starts, k={args.k}; L2 and ratio to the best trivial [95% CI] at each k")
        cells = " | ".join(f"L2 k={k} | ratio k={k}" for k in ks)
        print(f"| variant | {cells} | AUROC k={args.k} | s/step p50 | s/step p95 | fallbacks | wall s |")
        print("|---" * (2 * len(ks) + 6) + "|", flush=True)
        trivial = {t: open_loop(starts, resolve_predictor(t, args.world, args.m), 1, 32) for t in TRIVIAL}
        for label, name, kwargs in [(t, t, {}) for t in TRIVIAL] + variants:
            tic = time.perf_counter()
            result = trivial[label] if label in trivial else open_loop(starts, resolve_predictor(name, args.world, args.m, **kwargs), 1, 32)
            wall = time.perf_counter() - tic
            rows, _ = score(starts, {**trivial, label: result})
            mine = {r["k"]: r for r in rows if r["predictor"] == label}
            out += [{**r, "variant": label, "name": name, "kwargs": kwargs, "wall_s": wall} for r in mine.values()]
            r = mine[args.k]
            cells = " | ".join(f"{mine[k]['l2']:.3f} | {mine[k]['ratio']:.3f} [{mine[k]['ratio_lo']:.3f}, {mine[k]['ratio_hi']:.3f}]" for k in ks)
            print(
                f"| {label} | {cells} | {r['auroc']:.3f} | {r['s_per_step_p50']:.4f} | {r['s_per_step_p95']:.4f} | {r['fallback_rate']:.3f} | {wall:.1f} |",
                flush=True,
            )
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
