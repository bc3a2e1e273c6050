"""Paired force tables of the issue-34 studies from their committed run folders (runs nothing).

Per setting, means over the seeds finished in every compared folder: Ks in trials 2, 3 and 5,
the max and the top-5 % stick force of trials 2-4, their paired differences to baseline-1 of
the same seeds with Student-t 95 % intervals, and the tracking error at trial 8 (cm). Tables:

- the paper-literal model (``paper_mixing_full_paper_model_runs``) against its own baseline-1,
  and the delta-target grid (``paper_mixing_full_runs``) on the same seeds;
- the prior-measure pilot (``paper_mixing_full_prior_measure_runs``) against the grid's
  baseline-1, (6, 6) and (9, 9) on the same seeds.

    python benchmarks/contact_safety_pilot.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from csmbrl.loop.results import load_trial, top_fraction_mean
from csmbrl.studies.study import mean_ci95

RESULTS = Path(__file__).resolve().parent / "results"
N_TRIALS = 12


def run_record(run: Path) -> dict[str, object] | None:
    """Max / top-5 % force of trials 2-4, Ks per trial, error at trial 8; None if unfinished."""
    files = sorted(run.glob("trial_*.npz"))
    if len(files) < N_TRIALS:
        return None
    logs = [load_trial(f) for f in files]
    f24 = np.concatenate([np.asarray(lg["contact_force"], dtype=float) for lg in logs[1:4]])
    return {"max": float(f24.max()), "top5": top_fraction_mean(f24, 0.05),
            "Ks": [float(np.mean(lg["Ks"])) for lg in logs],
            "err8": 100.0 * float(np.mean(logs[7]["tracking_error"]))}


def table(rows: list[tuple[str, Path]], base: Path, seeds: list[str]) -> str:
    """Markdown table of ``rows`` (name, setting folder) paired with ``base`` on ``seeds``."""
    b = [run_record(base / s) for s in seeds]
    out = ["| setting | Ks, trials 2 / 3 / 5 | max force, trials 2-4 | paired minus baseline-1 "
           "(95 %) | top-5 % force, trials 2-4 | paired (95 %) | error at trial 8 |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, folder in rows:
        recs = [run_record(folder / s) for s in seeds]
        ks = np.mean([r["Ks"] for r in recs], axis=0)
        cells = [name, f"{ks[1]:.2f} / {ks[2]:.2f} / {ks[4]:.2f}",
                 f"{np.mean([r['max'] for r in recs]):.1f} N"]
        for key in ("max", "top5"):
            if folder == base:
                diff = "-"
            else:
                m, (lo, hi) = mean_ci95([r[key] - q[key] for r, q in zip(recs, b, strict=True)])
                diff = f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}] N"
            cells.append(diff)
            if key == "max":
                cells.append(f"{np.mean([r['top5'] for r in recs]):.1f} N")
        cells.append(f"{np.mean([r['err8'] for r in recs]):.2f} cm")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def finished(folders: list[Path]) -> list[str]:
    """Seed folder names finished in every one of ``folders``."""
    names = sorted(p.name for p in folders[0].glob("seed_*"))
    return [s for s in names if all(run_record(f / s) for f in folders)]


def main() -> None:
    grid, paper = RESULTS / "paper_mixing_full_runs", RESULTS / "paper_mixing_full_paper_model_runs"
    prior = RESULTS / "paper_mixing_full_prior_measure_runs" / "contact-safe_as1_at1_prior"
    names = ("baseline-1", "contact-safe_as6_at6", "contact-safe_as9_at6")
    seeds = finished([paper / n for n in names])
    print(f"paper-literal model, seeds {seeds}")
    print(table([(n, paper / n) for n in names], paper / "baseline-1", seeds))
    print("\ndelta-target grid, the same seeds")
    print(table([(n, grid / n) for n in names], grid / "baseline-1", seeds))
    seeds = finished([prior, grid / "baseline-1"])
    print(f"\nprior-measure pilot against the grid, seeds {seeds}")
    print(table([("baseline-1 (grid)", grid / "baseline-1"), ("prior, ln alpha 1", prior),
                 ("(6, 6) (grid)", grid / "contact-safe_as6_at6"),
                 ("(9, 9) (grid)", grid / "contact-safe_as9_at9")], grid / "baseline-1", seeds))


if __name__ == "__main__":
    main()
