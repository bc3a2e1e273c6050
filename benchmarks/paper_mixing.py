"""The paper's simulated mixing protocol (Sec. V-B, Figs. 7-8): settings x seeds of Algorithm 1.

Full protocol: 12 trials x 100 steps x 0.1 s, 900 particles, 20 seeds, the settings
alpha_s, alpha_t in {0, e^6, e^9} (alpha_s = alpha_t = 0 is baseline-1) and baseline-2
(ln alpha_s = ln alpha_t = 6 with ||Sigma_p|| replaced by 1/N). ``--quick`` is a laptop size:
baseline-1, contact-safe ln alpha = 6 and baseline-2, 2 seeds, 8 trials x 50 steps, 100
particles, M = 30. ``--u-max`` sets the base limits |u| <= u_max in rad/s per 0.1 s step
(default 0.2, the paper's number; docs/design.md).

Prints the table (tracking error at trial 8, mean top-5% stick force per setting) and writes
``--out`` (default ``benchmarks/results/paper_mixing.json``): setting name -> at least
``error_trial8_cm`` and ``top5_force_n``, plus the per-trial curves, the protocol and the wall
time per run over the simulated time. Every run writes its trials under ``--runs-dir`` as they
finish (default ``runs/paper_mixing_<size>_u<u_max>``); rerunning the same command resumes where
it stopped. Figures go to ``--runs-dir``/figures.

    python benchmarks/paper_mixing.py --quick
    python benchmarks/paper_mixing.py --workers 16 --address ray://head:10001
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from csmbrl.cli import format_settings_table
from csmbrl.limits import PAPER_U_MAX
from csmbrl.mbrl import MBRLConfig
from csmbrl.plots import make_figures
from csmbrl.results import aggregate_settings, write_json
from csmbrl.sweep import run_sweep, sweep_specs

FULL: dict[str, Any] = {
    "settings": ["baseline-1", "contact-safe:off:6", "contact-safe:off:9",
                 "contact-safe:6:off", "contact-safe:6:6", "contact-safe:6:9",
                 "contact-safe:9:off", "contact-safe:9:6", "contact-safe:9:9",
                 "baseline-2:6:6"],
    "seeds": 20, "trials": 12, "steps": 100, "particles": 900, "features": 65,
}
QUICK: dict[str, Any] = {
    "settings": ["baseline-1", "contact-safe:6:6", "baseline-2:6:6"],
    "seeds": 2, "trials": 8, "steps": 50, "particles": 100, "features": 30,
}
DT_S = 0.1  # mixing step interval (paper Sec. V-A)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="laptop size (see module doc)")
    parser.add_argument("--out", default="benchmarks/results/paper_mixing.json")
    parser.add_argument("--runs-dir", help="per-run folders (default: runs/paper_mixing_...)")
    parser.add_argument("--seeds", type=int, help="override the number of seeds")
    parser.add_argument("--workers", type=int, help="local processes (default: all cores)")
    parser.add_argument("--address", help="Ray (ray://) or Dask (tcp://) cluster address")
    parser.add_argument("--u-max", type=float, default=PAPER_U_MAX,
                        help="base limit |u| (rad/s per step)")
    args = parser.parse_args()
    proto = dict(QUICK if args.quick else FULL)
    if args.seeds is not None:
        if args.seeds < 1:
            parser.error("--seeds must be >= 1")
        proto["seeds"] = args.seeds
    out = Path(args.out)
    if not args.u_max > 0:
        parser.error("--u-max must be > 0")
    proto["u_max"] = args.u_max
    runs_dir = Path(args.runs_dir) if args.runs_dir else \
        Path("runs") / f"paper_mixing_{'quick' if args.quick else 'full'}_u{args.u_max:g}"
    base = MBRLConfig(n_trials=proto["trials"], n_steps=proto["steps"]).override(
        {"model.lgmff.n_features": proto["features"]})
    specs = sweep_specs("mixing", proto["settings"], list(range(proto["seeds"])), base, runs_dir,
                        n_particles=proto["particles"], resume=True, u_max=args.u_max)
    print(f"paper_mixing{' --quick' if args.quick else ''}: {len(proto['settings'])} settings x "
          f"{proto['seeds']} seeds, {proto['trials']} trials x {proto['steps']} steps x {DT_S} s, "
          f"{proto['particles']} particles, M = {proto['features']}, "
          f"|u| <= {args.u_max} rad/s/step -> {runs_dir}")
    t0 = time.perf_counter()
    results = run_sweep(specs, address=args.address, workers=args.workers)
    wall = time.perf_counter() - t0
    agg = aggregate_settings(runs_dir)
    sim_s = proto["trials"] * proto["steps"] * DT_S
    for name, rec in agg.items():
        walls = [r["wall_time_s"] for r in results if r["setting_name"] == name]
        rec["protocol"] = {k: v for k, v in proto.items() if k != "settings"}
        # runs share the cores (and resumed runs only count their new trials): an upper bound
        rec["wall_over_sim_time"] = float(np.mean(walls) / sim_s) if walls else None
    write_json(out, agg)
    print(format_settings_table(agg))
    b1 = agg.get("baseline-1")
    cs = agg.get("contact-safe(ln_as=6,ln_at=6)")
    if b1 and cs:
        ratio = cs["top5_force_n"] / b1["top5_force_n"] if b1["top5_force_n"] > 0 else float("nan")
        print(f"targets: error@trial{b1['error_trial']} < 2 cm: baseline-1 "
              f"{b1['error_trial8_cm']:.2f} cm, contact-safe(6,6) {cs['error_trial8_cm']:.2f} cm; "
              f"top-5% force contact-safe(6,6) / baseline-1 = {ratio:.2f}")
    print(f"wall time {wall:.1f} s for {len(specs)} runs; wrote {out}")
    for path in make_figures(runs_dir):
        print(f"figure {path}")


if __name__ == "__main__":
    main()
