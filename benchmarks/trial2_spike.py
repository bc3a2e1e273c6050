"""Why contact-safe (6, 6) pushes harder than baseline-1 in trial 2 (issue 34 item 4): the data.

Reads the committed Fig. 7 grid (``benchmarks/results/paper_mixing_full_runs``: 900 particles,
M = 65, delta targets, 20 seeds) and reports, per setting, means over the seeds of: the largest
|u| and |joint velocity| of trial 1 (random controls inside the limits in force, scaled by the
prior's Ks), the largest joint velocity of trial 2, the fraction of trial-2 steps faster than
every step of trial 1 (the model extrapolates there), trial 2's max contact force, mean Ks and
median ||Sigma_p||_2. ``--extra NAME=DIR`` adds the runs of another folder (e.g. the
prior-measure runs, whose model config is the grid's); every setting is also paired, seed by
seed, with baseline-1 and contact-safe (6, 6) of the grid on the seeds both have: the mean
difference of trial 2's max force and its Student-t 95 % interval (``--pair-with NAME`` pairs
with other settings instead, e.g. a baseline-1 of the same code as the extra runs). Runs
nothing; writes
``benchmarks/results/trial2_spike.json``.

    python benchmarks/trial2_spike.py --extra prior_as1_at1=benchmarks/results/\
paper_mixing_full_prior_measure_runs/contact-safe_as1_at1_prior
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from csmbrl.loop.results import load_trial, write_json
from csmbrl.provenance import environment
from csmbrl.studies.study import mean_ci95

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


def _paired(recs: dict[int, dict[str, float]], ref: dict[int, dict[str, float]],
            key: str) -> dict[str, object]:
    """Mean over the common seeds of recs[key] - ref[key] and its 95 % interval."""
    seeds = sorted(set(recs) & set(ref))
    diff = np.array([recs[s][key] - ref[s][key] for s in seeds])
    if len(seeds) < 2:
        return {"seeds": len(seeds), "mean": float(diff.mean()) if seeds else None, "ci95": None}
    mean, ci = mean_ci95(diff)
    return {"seeds": len(seeds), "mean": float(mean), "ci95": [float(ci[0]), float(ci[1])]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path,
                    default=ROOT / "benchmarks" / "results" / "paper_mixing_full_runs")
    ap.add_argument("--extra", action="append", default=[], metavar="NAME=DIR",
                    help="another setting's run folder (its seed_* folders), paired with the grid")
    ap.add_argument("--pair-with", action="append", default=None, metavar="NAME",
                    help="settings every other is paired with (default: the grid's baseline-1 "
                         "and contact-safe_as6_at6; e.g. an --extra baseline-1 rerun by the "
                         "code of the --extra runs)")
    ap.add_argument("--out", type=Path,
                    default=ROOT / "benchmarks" / "results" / "trial2_spike.json")
    args = ap.parse_args(argv)
    folders = {setting: args.runs / setting for setting in SETTINGS}
    for item in args.extra:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            ap.error(f"--extra takes NAME=DIR, got {item!r}")
        folders[name] = Path(path)
    by_seed: dict[str, dict[int, dict[str, float]]] = {}
    for name, folder in folders.items():
        by_seed[name] = {int(r.name.split("_")[1]): run_record(r)
                         for r in sorted(folder.glob("seed_*")) if (r / "trial_001.npz").exists()}
    refs = args.pair_with or ["baseline-1", "contact-safe_as6_at6"]
    rows = []
    for name, recs in by_seed.items():
        if not recs:
            continue
        first = next(iter(recs.values()))
        mean = {k: float(np.mean([r[k] for r in recs.values()])) for k in first}
        paired = {f"max_force_trial2_minus_{ref}": _paired(recs, by_seed[ref], "max_force_trial2_n")
                  for ref in refs if ref != name and by_seed.get(ref)}
        rows.append({"setting": name, "seeds": len(recs), "folder": _rel(folders[name]), **mean,
                     **paired})
        print(name, json.dumps({k: round(v, 4) for k, v in mean.items()}))
        for key, val in paired.items():
            print(f"  {key}: {val}")
    write_json(args.out, {"rows": rows, "runs": _rel(args.runs), "environment": environment()})
    print(f"wrote {args.out}")


def _rel(path: Path) -> str:
    """path relative to the repository where it lies inside it, else absolute."""
    full = path.resolve()
    return str(full.relative_to(ROOT)) if full.is_relative_to(ROOT) else str(full)


if __name__ == "__main__":
    main()
