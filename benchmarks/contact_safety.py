"""Issue 34's results file from the committed run folders (runs nothing):
``benchmarks/results/contact_safety.json`` and the figures ``figures/contact_safety_*.png``.

One row per setting, task and measure: each setting paired with the baseline-1 of the same model
preset on the seeds finished in both. The prior-measure folder holds its own baseline-1, rerun
by the code of its contact-safe runs: the grid's baseline-1 has the same configuration but was
made by earlier code and packages and is not reproduced by today's (docs/mbrl.md); only a
folder without one is paired with the grid's, whose configuration is then checked to match.
Mixing rows: the max and top-5 % stick force of trials
2-4 (the young model), their paired differences to baseline-1 with Student-t 95 % intervals
(csmbrl.studies.tune), the ratio of the mean maxima, the error at trial 8 and Ks per trial.
Scooping rows carry the largest |joint torque| per step instead (N m): top-5 % and max of trials
2-4, the scooping study's top-5 % (mean over all trials), and the successful scoops and
particles spilled per seed (the runs' replayed outcomes); ``--scooping-prior`` holds runs under
the prior measure, paired with ``--scooping``'s baseline-1. One row per gymnasium example
(``--examples``: their ``--json`` files per setting) with the final error, paired with baseline-1.
Prints a markdown table of the rows.

    python benchmarks/contact_safety.py [--grid DIR] [--paper-model DIR] [--prior DIR] \
        [--scooping DIR] [--scooping-prior DIR] [--examples DIR] [--out JSON] [--figures DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.loop.config import MBRLConfig
from csmbrl.loop.mbrl import upgrade_run_config
from csmbrl.loop.results import load_trials, top_fraction_mean, write_json
from csmbrl.provenance import environment
from csmbrl.studies.safety_plots import plot_ks_by_measure, plot_tradeoff
from csmbrl.studies.study import mean_ci95
from csmbrl.studies.tune import collect_records, paired_statistics, peak_signal
from csmbrl.studies.tune import statistics_from_records as tradeoff_stats

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DEFAULT = MBRLConfig().setting_name  # contact-safe (6, 6), measure "paper": LimitsConfig's
#: config keys a paired setting may differ in from its baseline-1 (what the setting is)
SETTING_KEYS = ("limits.setting", "limits.ln_alpha_s", "limits.ln_alpha_t", "limits.measure",
                "setting_name", "seed")


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def config_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Keys (dotted) in which two config.json files differ, read in today's form
    (upgrade_run_config: fields added since take their defaults), setting keys left out."""
    fa, fb = _flat(upgrade_run_config(a)), _flat(upgrade_run_config(b))
    return sorted(k for k in set(fa) | set(fb) if k not in SETTING_KEYS and fa.get(k) != fb.get(k))


def preset(config: dict[str, Any]) -> str:
    """The model preset of a run: "delta" (this project's default) or "paper-literal"."""
    return "paper-literal" if config.get("model", {}).get("targets") == "absolute" else "delta"


def _rel(p: str | Path) -> str:
    q = Path(p).resolve()
    return str(q.relative_to(ROOT)) if q.is_relative_to(ROOT) else str(q)


def all_trials_top5_torque(run_dir: str) -> float:
    """The scooping study's top-5 % torque of a run: per trial the top-5 % of max_j |tau_j| over
    its steps, mean over trials (csmbrl.loop.replay.scoop_record, from the trial logs)."""
    return float(np.mean([top_fraction_mean(peak_signal(lg, "torque"), 0.05)
                          for lg in load_trials(run_dir)]))


def scooping_outcomes(run_dir: str) -> tuple[float, float]:
    """(successful scoops, particles spilled) of a scooping run over its trials, from the
    after-run replay's ``outcomes.json`` (csmbrl.loop.replay.scooping_outcomes)."""
    trials = json.loads((Path(run_dir) / "outcomes.json").read_text())["trials"]
    n_run = len(list(Path(run_dir).glob("trial_*.npz")))
    if len(trials) != n_run:  # a replay cut short (or still running) would undercount
        raise ValueError(f"{run_dir}: outcomes.json holds {len(trials)} replayed trials of "
                         f"{n_run}; rerun benchmarks/paper_scooping.py on it to finish the replay")
    return float(sum(bool(t["scoop"]) for t in trials)), float(sum(t["spilled"] for t in trials))


def rows_of(groups: dict[str, Any], base: dict[str, Any], base_dir: Path, task: str,
            torque: bool) -> list[dict[str, Any]]:
    """Rows of every setting in ``groups`` paired with ``base``'s baseline-1."""
    b1 = base["baseline-1"]
    q, unit = ("torque", "nm") if torque else ("force", "n")
    out = []
    for name, g in groups.items():
        lim = g["limits"]
        is_b1 = name == "baseline-1" and g is b1
        st = paired_statistics(g["runs"], None if is_b1 else b1["runs"])
        row: dict[str, Any] = {
            "task": task, "setting": name, "measure": lim["measure"],
            "ln_alpha_s": lim["ln_alpha_s"], "ln_alpha_t": lim["ln_alpha_t"],
            "seeds": st["seeds"], "model_preset": preset(g["config"]),
            "run_folder": _rel(g["dirs"][0]), "baseline_1_folder": _rel(b1["dirs"][0]),
            "config_differences_to_baseline_1": config_differences(g["config"], b1["config"]),
            f"max_{q}_trials_2_4_{unit}": st["peak"],
            f"max_{q}_ratio_to_baseline_1": 1.0 if is_b1 else st["peak_ratio"],
            f"max_{q}_diff_ci95": None if is_b1 else st["peak_diff_ci95"],
            f"top5_{q}_trials_2_4_{unit}": st["top5"],
            f"top5_{q}_diff_ci95": None if is_b1 else st["top5_diff_ci95"],
            "error_trial8_cm": st["error_trial8_cm"],
            "error_trial8_cm_ci95": st["error_trial8_cm_ci95"],
            "ks_by_trial": st["ks_by_trial"], "trials_to_2cm": st["trials_to_target"],
            "seeds_reaching_2cm": st["n_reached"]}
        if torque:  # the scooping study's statistic, over all trials, paired the same way
            a = [all_trials_top5_torque(g["runs"][s]["run_dir"]) for s in st["seeds"]]
            b = [all_trials_top5_torque(b1["runs"][s]["run_dir"]) for s in st["seeds"]]
            row["top5_torque_nm"] = float(np.mean(a))
            row["top5_torque_diff_ci95"] = None if is_b1 else \
                [float(v) for v in mean_ci95(np.subtract(a, b))[1]]
            oa = np.array([scooping_outcomes(g["runs"][s]["run_dir"]) for s in st["seeds"]])
            ob = np.array([scooping_outcomes(b1["runs"][s]["run_dir"]) for s in st["seeds"]])
            row["scoops_per_seed"] = float(oa[:, 0].mean())
            row["spilled_per_seed"] = float(oa[:, 1].mean())
            row["scoops_diff_ci95"] = None if is_b1 else \
                [float(v) for v in mean_ci95(oa[:, 0] - ob[:, 0])[1]]
            row["spilled_diff_ci95"] = None if is_b1 else \
                [float(v) for v in mean_ci95(oa[:, 1] - ob[:, 1])[1]]
        out.append(row)
    return out


#: gymnasium examples: file stem -> (env id, per-trial key, what it is)
EXAMPLES = {"reacher": ("Reacher-v5", "final_cm", "final fingertip distance, last trial [cm]"),
            "pendulum": ("Pendulum-v1", "mean_err_rad", "mean angle error, last trial [rad]"),
            "inverted_pendulum": ("InvertedPendulum-v5", "mean_abs_theta",
                                  "mean |pole angle|, last trial [rad]")}
#: the examples' settings (file tag -> row fields and the options that ran them)
EXAMPLE_SETTINGS = {
    "baseline-1": ("baseline-1", "paper", None, None, "--setting baseline-1"),
    "paper66": ("contact-safe(ln_as=6,ln_at=6)", "paper", 6.0, 6.0,
                "--setting contact-safe --set measure=paper --set ln_alpha_s=6 "
                "--set ln_alpha_t=6"),
    "prior22": ("contact-safe(ln_as=2,ln_at=2,measure=prior)", "prior", 2.0, 2.0,
                "--setting contact-safe --set measure=prior --set ln_alpha_s=2 "
                "--set ln_alpha_t=2"),
    "prior15": ("contact-safe(ln_as=1.5,ln_at=1.5,measure=prior)", "prior", 1.5, 1.5,
                "--setting contact-safe --set measure=prior --set ln_alpha_s=1.5 "
                "--set ln_alpha_t=1.5"),
    "prior175": ("contact-safe(ln_as=1.75,ln_at=1.75,measure=prior)", "prior", 1.75, 1.75,
                 "--setting contact-safe --set measure=prior --set ln_alpha_s=1.75 "
                 "--set ln_alpha_t=1.75")}


def example_rows(folder: Path) -> list[dict[str, Any]]:
    """A row per gymnasium example and setting from ``folder/{stem}_{tag}.json`` (the examples'
    ``--json``, tags of :data:`EXAMPLE_SETTINGS`): the last trial's error per seed, its mean and
    95 % interval, paired with baseline-1 on the same seeds (the difference's interval)."""
    rows = []
    for stem, (env, key, what) in EXAMPLES.items():
        base_path = folder / f"{stem}_baseline-1.json"
        base = {s["seed"]: s["trials"][-1][key] for s in json.loads(base_path.read_text())} \
            if base_path.exists() else {}
        for tag, (setting, measure, las, lat, opts) in EXAMPLE_SETTINGS.items():
            path = folder / f"{stem}_{tag}.json"
            if not path.exists():
                continue
            final = {s["seed"]: s["trials"][-1][key] for s in json.loads(path.read_text())}
            seeds = sorted(final)
            m, ci = mean_ci95([final[k] for k in seeds])
            row: dict[str, Any] = {
                "task": env, "setting": setting, "measure": measure, "ln_alpha_s": las,
                "ln_alpha_t": lat, "seeds": seeds, "source": _rel(path),
                "command": f"python examples/{stem}_mbrl.py --seeds {' '.join(map(str, seeds))} "
                           f"{opts} --json {_rel(path)}",
                "final_error": float(m), "final_error_ci95": [float(v) for v in ci],
                "final_error_is": what, "trials": len(json.loads(path.read_text())[0]["trials"])}
            common = [k for k in seeds if k in base]
            if tag != "baseline-1" and len(common) >= 2:
                dm, dci = mean_ci95([final[k] - base[k] for k in common])
                row.update({"final_error_baseline_1": float(np.mean([base[k] for k in common])),
                            "final_error_diff": float(dm),
                            "final_error_diff_ci95": [float(v) for v in dci],
                            "not_worse_than_baseline_1": bool(dci[0] <= 0.0)})
            rows.append(row)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of the arm rows: max / top-5 % of trials 2-4 and paired intervals."""
    def ci(c: list[float | None] | None) -> str:
        if c is None:
            return "-"
        if any(v is None or not np.isfinite(v) for v in c):
            return "n/a (one seed)"
        return "[" + ", ".join(f"{v:+.1f}" for v in c) + "]"

    out = ["| task | preset | setting | seeds | Ks, trials 2 / 3 / 5 | max, trials 2-4 | ratio | "
           "paired (95 %) | top-5 %, trials 2-4 | paired (95 %) | error at trial 8 [cm] |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "ks_by_trial" not in r:
            continue
        q, u = ("torque", "nm") if r["task"] == "scooping" else ("force", "n")
        ks = r["ks_by_trial"]
        out.append(f"| {r['task']} | {r['model_preset']} | {r['setting']} | {len(r['seeds'])} | "
                   f"{ks[1]:.2f} / {ks[2]:.2f} / {ks[4]:.2f} | "
                   f"{r[f'max_{q}_trials_2_4_{u}']:.1f} | "
                   f"{r[f'max_{q}_ratio_to_baseline_1']:.2f} | {ci(r[f'max_{q}_diff_ci95'])} | "
                   f"{r[f'top5_{q}_trials_2_4_{u}']:.1f} | {ci(r[f'top5_{q}_diff_ci95'])} | "
                   f"{r['error_trial8_cm']:.2f} |")
    return "\n".join(out)


def example_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of the gymnasium rows: final error and its paired difference."""
    out = ["| task | setting | seeds | final error (95 %) | minus baseline-1 (95 %) | error is |",
           "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "final_error" not in r:
            continue
        ci = r["final_error_ci95"]
        diff = "-" if "final_error_diff" not in r else \
            f"{r['final_error_diff']:+.3f} [{r['final_error_diff_ci95'][0]:+.3f}, " \
            f"{r['final_error_diff_ci95'][1]:+.3f}]"
        out.append(f"| {r['task']} | {r['setting']} | {len(r['seeds'])} | {r['final_error']:.3f} "
                   f"[{ci[0]:.3f}, {ci[1]:.3f}] | {diff} | {r['final_error_is']} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=Path, default=RESULTS / "paper_mixing_full_runs")
    ap.add_argument("--paper-model", type=Path,
                    default=RESULTS / "paper_mixing_full_paper_model_runs")
    ap.add_argument("--prior", type=Path, default=RESULTS / "paper_mixing_full_prior_measure_runs")
    ap.add_argument("--scooping", type=Path, default=RESULTS / "paper_scooping_full_runs")
    ap.add_argument("--scooping-prior", type=Path,
                    default=RESULTS / "paper_scooping_full_prior_measure_runs",
                    help="scooping runs under measure prior, paired with --scooping's baseline-1")
    ap.add_argument("--examples", type=Path, default=RESULTS / "contact_safety_examples",
                    help="the gymnasium examples' --json files, {stem}_{setting tag}.json")
    ap.add_argument("--out", type=Path, default=RESULTS / "contact_safety.json")
    ap.add_argument("--figures", type=Path, default=RESULTS / "figures")
    args = ap.parse_args(argv)

    grid = collect_records(args.grid)
    paper = collect_records(args.paper_model)
    prior = collect_records(args.prior)
    scoop = collect_records(args.scooping, metric="torque")
    scoop_prior = collect_records(args.scooping_prior, metric="torque") \
        if args.scooping_prior.is_dir() else {}
    prior_base, prior_base_dir = (prior, args.prior) if "baseline-1" in prior else (grid, args.grid)
    rows = (rows_of(grid, grid, args.grid, "mixing", False)
            + rows_of(paper, paper, args.paper_model, "mixing", False)
            + rows_of(prior, prior_base, prior_base_dir, "mixing", False)
            + rows_of(scoop, scoop, args.scooping, "scooping", True)
            + rows_of(scoop_prior, scoop, args.scooping, "scooping", True)
            + example_rows(args.examples))
    checks = {r["setting"]: r["config_differences_to_baseline_1"] for r in rows
              if r.get("measure") == "prior" and r["task"] == "mixing"}
    write_json(args.out, {
        "default": DEFAULT, "rows": rows, "environment": environment(),
        "force_window": "trials 2-4 (1-based), steps pooled; top-5 % = mean of the largest "
                        "ceil(0.05 n) of them",
        "pairing": "each setting with the baseline-1 of the same model preset on the seeds "
                   "finished in both; differences and intervals are paired per seed "
                   "(Student-t 95 %)",
        "prior_measure_baseline_check": {
            "baseline_1": _rel(prior_base_dir / "baseline-1"),
            "config_differences": checks,
            "same_config": all(not v for v in checks.values())}})
    print(table(rows))
    print(example_table(rows))
    print(f"prior-measure rows against {_rel(prior_base_dir / 'baseline-1')}: config differences "
          f"{checks}")

    def runs(groups: dict[str, Any], names: list[str]) -> dict[str, list[Path]]:
        return {n: [Path(r["run_dir"]) for r in groups[n]["runs"].values()]
                for n in names if n in groups}

    cs = [n for n in grid if n.startswith("contact-safe(ln_as=6") or
          n.startswith("contact-safe(ln_as=9")]
    paths = plot_ks_by_measure({
        "paper, delta model": runs(grid, ["baseline-1", "baseline-2(ln_as=6,ln_at=6)", *cs]),
        "paper, paper-literal model": runs(paper, list(paper)),
        "prior, delta model": {**runs(prior_base, ["baseline-1"]), **runs(prior, list(prior))},
        **({"scooping, paper and prior": {**runs(scoop, list(scoop)),
                                          **runs(scoop_prior, list(scoop_prior))}}
           if scoop_prior else {})},
        args.figures / "contact_safety_ks_by_trial", formats=["png"])
    for stem, groups, base, measure, metric in (
            ("paper", grid, grid, "paper", "force"),
            ("paper_literal", paper, paper, "paper", "force"),
            ("prior", prior, prior_base, "prior", "force"),
            ("scooping", scoop, scoop, "paper", "torque"),
            ("scooping_prior", scoop_prior, scoop, "prior", "torque")):
        if not groups:
            continue
        st = tradeoff_stats(groups, base, measure, metric, 2.0)
        paths += plot_tradeoff(st, args.figures / f"contact_safety_tradeoff_{stem}",
                               formats=["png"])
    print(f"wrote {_rel(args.out)}, " + ", ".join(_rel(p) for p in paths))


if __name__ == "__main__":
    main()
