"""Why contact-safe (6, 6) pushes harder than baseline-1 in trial 2 (issue 34 item 4): the data.

Reads the committed Fig. 7 grid (``benchmarks/results/paper_mixing_full_runs``: 900 particles,
M = 65, delta targets, 20 seeds) and reports, per setting, means over the seeds of: the largest
|u| and |joint velocity| of trial 1 (random controls inside the limits in force, scaled by the
prior's Ks), the largest joint velocity of trial 2, the fraction of trial-2 steps faster than
every step of trial 1 (the model extrapolates there), trial 2's max contact force, mean Ks and
median ||Sigma_p||_2. Runs nothing; writes ``benchmarks/results/trial2_spike.json``.

    python benchmarks/trial2_spike.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from csmbrl.loop.results import load_trial, write_json
from csmbrl.provenance import environment

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = ("baseline-1", "contact-safe_as6_at6", "contact-safe_as9_at6", "contact-safe_as9_at9",
            "baseline-2_as6_at6")


def run_record(run: Path) -> dict[str, float]:
    """The trial-1 / trial-2 quantities of one run folder (a 2-joint arm: velocities 4:6)."""
    t1, t2 = load_trial(run / "trial_000.npz"), load_trial(run / "trial_001.npz")
    v1, v2 = np.abs(t1["state"][:, 4:6]), np.abs(t2["state"][:, 4:6])
    force = np.asarray(t2["contact_force"], dtype=float)  # (L,) N
    return {"max_u_trial1": float(np.abs(t1["control"]).max()),
            "max_v_trial1": float(v1.max()), "max_v_trial2": float(v2.max()),
            "frac_trial2_faster_than_trial1": float(np.mean(v2.max(axis=1) > v1.max())),
            "max_force_trial2_n": float(force.max()), "mean_Ks_trial2": float(t2["Ks"].mean()),
            "median_sigma_p_trial2": float(np.median(t2["sigma_p_norm"]))}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path,
                    default=ROOT / "benchmarks" / "results" / "paper_mixing_full_runs")
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks" / "results" / "trial2_spike.json")
    args = ap.parse_args(argv)
    rows = []
    for setting in SETTINGS:
        runs = sorted((args.runs / setting).glob("seed_*"))
        recs = [run_record(r) for r in runs if (r / "trial_001.npz").exists()]
        if not recs:
            continue
        mean = {k: float(np.mean([r[k] for r in recs])) for k in recs[0]}
        rows.append({"setting": setting, "seeds": len(recs), **mean})
        print(setting, json.dumps({k: round(v, 4) for k, v in mean.items()}))
    write_json(args.out, {"rows": rows, "runs": str(args.runs.resolve().relative_to(ROOT)),
                          "environment": environment()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
