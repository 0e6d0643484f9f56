"""What the entropy bonus does to PPO on the CPU learning test's configuration.

    python tools/entropy_estimators.py                       # 3 variants x 6 seeds, ~8 min on 2 cores
    python tools/entropy_estimators.py --seeds 6-11 --variants gaussian,no-bonus

Each variant trains the seeds in one vmapped program (CartpoleBalance at the learning test's
configuration, asabench.learning_check: 1.2e6 steps) and evaluates every seed every 10 iterations
(16 deterministic episodes). A final snapshot lands anywhere in the swings PPO makes at this batch,
so it reports each seed's best evaluation, the mean over the second half of the evaluations
("kept"), the last one, and the protagonist's entropy at the last iteration (as the variant's
estimator measures it; 'no-bonus' reports the Gaussian's). The README's design notes quote its
output.

Variants: 'gaussian' (the default: the unsquashed Gaussian's entropy), 'tanh' (brax's estimate for
the squashed policy) and 'no-bonus' (entropy_cost 0, which tells whether the bonus is the cause).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {"gaussian": {}, "tanh": {"entropy_estimator": "tanh"}, "no-bonus": {"entropy_cost": 0.0}}


def run(overrides: dict, seeds: list[int]) -> dict:
    from asabench import learning_check

    got = learning_check.track(seeds, overrides)
    evals = got["evals"]
    return {"before": got["before"], "best": evals.max(axis=0), "kept": evals[len(evals) // 2:].mean(axis=0),
            "last": evals[-1], "entropy": got["entropy"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-5", help="seeds vmapped in one program: a range 0-5 or a list 0,2,5")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    a = ap.parse_args(argv)
    from asabench import config, learning_check, provenance

    try:
        seeds = config.parse_seeds(a.seeds)
    except config.ConfigError as e:
        ap.exit(2, f"entropy_estimators: {e}\n")
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        ap.exit(2, f"entropy_estimators: unknown variant(s) {', '.join(unknown) or '(none given)'}; "
                   f"valid: {', '.join(VARIANTS)}\n")
    import jax
    import numpy as np

    print(f"CartpoleBalance PPO, {learning_check.CONFIG['num_timesteps']:.1e} steps, seeds {a.seeds}, code "
          f"{provenance.code_version()}, on {jax.devices()[0].device_kind}\n")
    print("| variant | untrained (mean) | best (median) | kept (mean) | last, per seed | entropy at the end, per seed |")
    print("|---|---|---|---|---|---|")
    fmt = lambda xs, p=0: ", ".join(f"{x:.{p}f}" for x in xs)  # noqa: E731
    for name in variants:
        r = run(VARIANTS[name], seeds)
        print(f"| {name} | {r['before'].mean():.0f} | {np.median(r['best']):.0f} | {r['kept'].mean():.0f} | "
              f"{fmt(r['last'])} | {fmt(r['entropy'], 2)} |", flush=True)


if __name__ == "__main__":
    main()
