"""Benchmark of the LGM-FF model: fit time, compiled moment-matched step, growth with N and M,
side by side with an exact GP (scikit-learn), and delta vs absolute targets.

    python benchmarks/model.py [--quick] [--out benchmarks/results/model.json]

Needs gcc on PATH (the compiled step) and scikit-learn (the exact GP; the package's test extra).
Prints a table and writes JSON with at least ``fit_s`` (6 outputs, N = 1200, hyperparameter
learning) and ``step_us`` (one compiled f_d step, D = 6 state + U = 2 control inputs, 6 outputs,
M = 65); per M also ``jac_us`` / ``jac_su_us``, the compiled Jacobian d s_next / d(s, u) through
the exact f_d and through ``fd_function(theta_derivatives=False)``, and at M = 65
``rollout3_jac_us`` / ``rollout3_jac_su_us`` (3 steps and their Jacobian in the 6 controls).
Beside today's path (CasADi's C of the MX graph) the hand-structured C of
``csmbrl.control.fd_native``, per M: ``native_step_us`` / ``native_jac_su_us``, timed
interleaved with ``step_us`` / ``jac_su_us`` in the same run (``side_by_side``: the minimum of
the rounds, their ratios and the 1-minute load average at each figure; the machine may be
shared, so compare only figures of one run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import minimize
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from csmbrl.control.fd_native import NATIVE_FLAGS
from csmbrl.control.fd_native_source import fd_native_source
from csmbrl.model.dynamics import DynamicsModel
from csmbrl.model.layout import StateLayout
from csmbrl.model.lgmff import LGMFF
from csmbrl.provenance import environment

LAYOUT = StateLayout(2)
CFLAGS_FAST = ["-O3", "-march=native", "-ffast-math"]
CFLAGS_PLAIN = ["-O2"]

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "fn.h"
/* CasADi's compressed pattern: {nrow, ncol, 1} when dense, else {nrow, ncol, colind, row} */
static casadi_int nnz(const casadi_int* sp) { return sp[2] == 1 ? sp[0] * sp[1] : sp[2 + sp[1]]; }
int main(int argc, char** argv) {
  int reps = atoi(argv[2]);
  casadi_int sz_arg, sz_res, sz_iw, sz_w, n_in = FN_n_in(), n_out = FN_n_out();
  FN_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double** arg = malloc(sz_arg * sizeof(double*));
  double** res = malloc(sz_res * sizeof(double*));
  casadi_int* iw = malloc((sz_iw + 1) * sizeof(casadi_int));
  double* w = malloc((sz_w + 1) * sizeof(double));
  FILE* fp = fopen(argv[1], "rb");
  double* in0 = NULL;
  for (casadi_int i = 0; i < n_in; ++i) {
    casadi_int n = nnz(FN_sparsity_in(i));
    double* x = malloc(n * sizeof(double));
    if (fread(x, sizeof(double), n, fp) != (size_t)n) {
      fprintf(stderr, "short input\n");
      return 1;
    }
    arg[i] = x;
    if (i == 0) in0 = x;
  }
  fclose(fp);
  double check = 0;
  for (casadi_int i = 0; i < n_out; ++i) res[i] = malloc(nnz(FN_sparsity_out(i)) * sizeof(double));
  FN(arg, res, iw, w, 0);
  struct timespec t0, t1;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (int k = 0; k < reps; ++k) {
    in0[0] += 1e-9;  /* a changing input: nothing can be hoisted out of the loop */
    FN(arg, res, iw, w, 0);
    check += res[0][0];
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  double us = ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / reps / 1e3;
  printf("%.6f %.17g\n", us, check);
  return 0;
}
"""


def arm_inputs(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 8) = [sin th (2); cos th (2); th_dot (2); u (2)] with uniform angles and speeds."""
    th = rng.uniform(-np.pi, np.pi, (n, 2))
    return np.hstack([np.sin(th), np.cos(th), rng.uniform(-1.5, 1.5, (n, 2)),
                      rng.uniform(-0.2, 0.2, (n, 2))])


def arm_next(X: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Next state (n, 6) of a damped, gravity-loaded two-joint arm (a known smooth map)."""
    th = np.arctan2(X[:, 0:2], X[:, 2:4])
    v, u = X[:, 4:6], X[:, 6:8]
    acc = u - 0.5 * np.sin(th) - 0.2 * np.sin(th[:, ::-1] + th) - 0.1 * v
    v_next = v + acc * dt
    th_next = th + 0.5 * (v + v_next) * dt
    return LAYOUT.from_angles(th_next, v_next)


def arm_data(rng: np.random.Generator, n: int, noise: float = 0.05
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs X, noisy delta targets Y and the noise-free delta targets."""
    X = arm_inputs(rng, n)
    clean = arm_next(X) - X[:, :6]
    return X, clean + noise * clean.std(0) * rng.standard_normal(clean.shape), clean


def time_lgmff_fit(X: np.ndarray, Y: np.ndarray, M: int, repeats: int) -> tuple[float, LGMFF]:
    times, model = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        model = LGMFF(n_features=M, seed=0).fit(X, Y)
        times.append(time.perf_counter() - t0)
    assert model is not None
    return float(np.median(times)), model


def exact_gp_fit_predict(X: np.ndarray, Y: np.ndarray, Xt: np.ndarray, max_iter: int
                         ) -> tuple[float, np.ndarray]:
    """Exact GP per output (ARD SE + white noise, evidence maximised with at most max_iter
    L-BFGS-B iterations, same start and standardisation as LGMFF); returns (fit s, mean)."""

    def optimizer(obj: Callable, x0: np.ndarray, bounds: np.ndarray
                  ) -> tuple[np.ndarray, float]:  # sklearn's optimizer protocol
        res = minimize(obj, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": max_iter})
        return res.x, res.fun

    xm, xs = X.mean(0), X.std(0)
    ym, ys = Y.mean(0), Y.std(0)
    Z, Zt = (X - xm) / xs, (Xt - xm) / xs
    D = X.shape[1]
    pred = np.empty((Xt.shape[0], Y.shape[1]))
    t0 = time.perf_counter()
    for i in range(Y.shape[1]):
        kernel = (ConstantKernel(1.0, (1e-4, 1e2)) * RBF(np.full(D, np.sqrt(D)), (1e-2, 1e3))
                  + WhiteKernel(1e-2, (1e-6, 10.0)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp = GaussianProcessRegressor(kernel, optimizer=optimizer).fit(Z, (Y[:, i] - ym[i])
                                                                          / ys[i])
        pred[:, i] = ym[i] + ys[i] * gp.predict(Zt)
    return time.perf_counter() - t0, pred


def compile_and_time(f: ca.Function, inputs: list[np.ndarray], flags: list[str], reps: int,
                     workdir: Path) -> tuple[float, float]:
    """Generate C for f, compile it with a timing loop, run it: (us per call, gcc seconds)."""
    workdir = workdir.resolve()
    name = f.name()
    src = workdir / f"{name}.c"
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    gen.add(f)
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        gen.generate()
    finally:
        os.chdir(cwd)
    (workdir / "fn.h").write_text(f'#include "{name}.h"\n')
    harness = workdir / f"main_{name}.c"
    harness.write_text(HARNESS.replace("FN", name))
    exe = workdir / f"bench_{name}_{'_'.join(flags).replace('-', '')}"
    t0 = time.perf_counter()
    subprocess.run(["gcc", *flags, "-o", str(exe), str(harness), str(src), "-lm"], check=True,
                   cwd=workdir)
    compile_s = time.perf_counter() - t0
    data = workdir / f"{name}.bin"
    np.concatenate([np.ravel(x, order="F") for x in inputs]).astype(np.float64).tofile(data)
    out = subprocess.run([str(exe), str(data), str(reps)], check=True, capture_output=True,
                         text=True).stdout.split()
    return float(out[0]), compile_s


def native_harness(dyn: DynamicsModel, flags: list[str], workdir: Path
                   ) -> tuple[dict[str, Path], float]:
    """Timing executables of ``f_d_native`` and ``jac_f_d_native`` (the functions
    ``build_native_fd`` loads) built from their C with HARNESS: ({name: exe}, gcc seconds)."""
    cfg = dyn.config
    src = workdir / "f_d_native.c"
    src.write_text(fd_native_source(dyn.layout.D, dyn.layout.U, cfg.n_features,
                                    cfg.targets == "delta", cfg.include_noise))
    exes, compile_s = {}, 0.0
    for fn in ("f_d_native", "jac_f_d_native"):
        (workdir / "fn.h").write_text(
            "#define casadi_int long long int\n"
            f"casadi_int {fn}_n_in(void);\ncasadi_int {fn}_n_out(void);\n"
            f"const casadi_int* {fn}_sparsity_in(casadi_int);\n"
            f"const casadi_int* {fn}_sparsity_out(casadi_int);\n"
            f"int {fn}_work(casadi_int*, casadi_int*, casadi_int*, casadi_int*);\n"
            f"int {fn}(const double**, double**, casadi_int*, double*, int);\n")
        harness = workdir / f"main_{fn}.c"
        harness.write_text(HARNESS.replace("FN", fn))
        exes[fn] = workdir / f"bench_{fn}"
        t0 = time.perf_counter()
        subprocess.run(["gcc", *flags, "-o", str(exes[fn]), str(harness), str(src), "-lm"],
                       check=True, cwd=workdir)
        compile_s += time.perf_counter() - t0
    return exes, compile_s


def run_exe(exe: Path, inputs: list[np.ndarray], reps: int, workdir: Path) -> float:
    """us per call of a HARNESS executable on the given inputs."""
    data = workdir / f"{exe.name}.bin"
    np.concatenate([np.ravel(x, order="F") for x in inputs]).astype(np.float64).tofile(data)
    out = subprocess.run([str(exe), str(data), str(reps)], check=True, capture_output=True,
                         text=True).stdout.split()
    return float(out[0])


def side_by_side(dyn: DynamicsModel, jac_su: ca.Function, s0: np.ndarray, u0: np.ndarray,
                 reps: int, rounds: int, workdir: Path) -> dict:
    """Today's compiled step and (s, u) Jacobian against the native ones, interleaved over
    ``rounds`` rounds in this process (min per figure, load average beside each)."""
    f = dyn.fd_function(theta_derivatives=False)
    theta = np.asarray(dyn.parameters())
    native_flags = [x for x in NATIVE_FLAGS if x not in ("-fPIC", "-shared")]
    exes, native_compile_s = native_harness(dyn, native_flags, workdir)
    figures: dict[str, list[tuple[float, float]]] = {k: [] for k in (
        "step_us", "jac_su_us", "native_step_us", "native_jac_su_us")}
    for _ in range(rounds):
        for key, run in (
            ("step_us", lambda: compile_and_time(f, [s0, u0, theta], CFLAGS_FAST, reps,
                                                 workdir)[0]),
            ("native_step_us", lambda: run_exe(exes["f_d_native"], [s0, u0, theta], reps,
                                               workdir)),
            ("jac_su_us", lambda: compile_and_time(jac_su, [s0, u0, theta], CFLAGS_FAST,
                                                   reps // 10, workdir)[0]),
            ("native_jac_su_us", lambda: run_exe(exes["jac_f_d_native"],
                                                 [s0, u0, theta, np.zeros(s0.size)],
                                                 reps // 4, workdir)),
        ):
            figures[key].append((run(), os.getloadavg()[0]))
    out: dict = {"rounds": rounds, "casadi_flags": " ".join(CFLAGS_FAST),
                 "native_flags": " ".join(native_flags), "native_compile_s": native_compile_s}
    for key, vals in figures.items():
        best = min(vals)
        out[key], out["loadavg_" + key] = best
        out["all_" + key] = [v for v, _ in vals]
    out["step_speedup"] = out["step_us"] / out["native_step_us"]
    out["jac_su_speedup"] = out["jac_su_us"] / out["native_jac_su_us"]
    return out


def trained_dynamics(M: int, n: int, seed: int = 0) -> DynamicsModel:
    rng = np.random.default_rng(seed)
    X = arm_inputs(rng, n)
    return DynamicsModel(LAYOUT, n_features=M, seed=seed, include_noise=False).fit(
        X[:, :6], X[:, 6:], arm_next(X))


def step_functions(model: DynamicsModel) -> tuple[ca.Function, ca.Function, ca.Function]:
    """f_d and d s_next / d(s, u) (12 x 14) through the exact f_d (custom Jacobian in s, u and
    theta) and through ``fd_function(theta_derivatives=False)`` (s and u only)."""
    f = model.fd_function()
    s, u, theta = ca.MX.sym("s", 12), ca.MX.sym("u", 2), ca.MX.sym("theta", model.n_params)
    jacs = []
    for name, g in (("jac_f_d", f), ("jac_su_f_d", model.fd_function(theta_derivatives=False))):
        jacs.append(ca.Function(name, [s, u, theta],
                                [ca.jacobian(g(s, u, theta), ca.vertcat(s, u))],
                                ["s", "u", "theta"], ["jac"]))
    return f, jacs[0], jacs[1]


def rollout_function(model: DynamicsModel, horizon: int, theta_derivatives: bool
                     ) -> ca.Function:
    """(s0, U (2H,), theta) -> (s_H, d s_H / d U): what a pMPC iteration needs from f_d."""
    f = model.fd_function(theta_derivatives=theta_derivatives)
    s0, U = ca.MX.sym("s0", 12), ca.MX.sym("U", 2 * horizon)
    theta = ca.MX.sym("theta", model.n_params)
    s = s0
    for k in range(horizon):
        s = f(s, U[2 * k : 2 * k + 2], theta)
    name = "rollout" if theta_derivatives else "rollout_su"
    return ca.Function(name, [s0, U, theta], [s, ca.jacobian(s, U)], ["s0", "U", "theta"],
                       ["s_H", "jac_U"])


def probe_state() -> tuple[np.ndarray, np.ndarray]:
    mu = LAYOUT.from_angles(np.array([0.6, -1.1]), np.array([0.3, -0.2]))
    return np.concatenate([mu, np.full(6, 1e-3)]), np.array([0.1, -0.05])


def vm_time_us(f: ca.Function, args: list, reps: int) -> float:
    dms = [ca.DM(a) for a in args]
    f.call(dms)
    t0 = time.perf_counter()
    for _ in range(reps):
        f.call(dms)
    return (time.perf_counter() - t0) / reps * 1e6


def mixing_transitions(episodes: int, n_particles: int, seed: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, U, S_next) from csmbrl/Mixing-v0 under seeded uniform random accelerations within
    the paper's limits (+-0.2 rad/s^2), as in the first trial of Algorithm 1."""
    import gymnasium as gym

    import csmbrl  # noqa: F401  (registers the environments)

    rng = np.random.default_rng(seed)
    env = gym.make("csmbrl/Mixing-v0", n_particles=n_particles)
    S, U, S_next = [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            u = rng.uniform(-0.2, 0.2, 2)
            nxt, _, term, trunc, _ = env.step(u)
            S.append(LAYOUT.from_angles(obs[:2], obs[2:]))
            U.append(u)
            S_next.append(LAYOUT.from_angles(nxt[:2], nxt[2:]))
            obs, done = nxt, term or trunc
    env.close()
    return np.array(S), np.array(U), np.array(S_next)


def compare_targets_on_mixing(episodes: int, n_particles: int) -> dict:
    """Held-out one-step error of delta vs absolute targets on mixing-task transitions (the
    last quarter of the episodes is held out)."""
    S, U, S_next = mixing_transitions(episodes, n_particles, seed=100)
    n_train = len(S) * 3 // 4
    out: dict = {"episodes": episodes, "n_particles": n_particles, "n_train": n_train}
    for targets in ("delta", "absolute"):
        dm = DynamicsModel(LAYOUT, n_features=65, seed=0, targets=targets,
                          include_noise=False)
        dm.fit(S[:n_train], U[:n_train], S_next[:n_train])
        pred = dm.predict(np.hstack([S[n_train:], np.zeros_like(S[n_train:])]), U[n_train:])
        err = pred[:, :6] - S_next[n_train:]
        out[targets] = {"rmse_pos": float(np.sqrt(np.mean(err[:, :4] ** 2))),
                        "rmse_vel": float(np.sqrt(np.mean(err[:, 4:] ** 2)))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sweeps (under 2 minutes)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/model.json"))
    parser.add_argument("--mixing-episodes", type=int, default=None,
                        help="episodes of csmbrl/Mixing-v0 for delta vs absolute (default 8, "
                             "0 with --quick)")
    args = parser.parse_args()
    if shutil.which("gcc") is None:
        raise SystemExit("gcc is needed to time the compiled moment-matched step")
    quick = args.quick
    rng = np.random.default_rng(0)
    result: dict = {"quick": quick, "machine": platform.processor() or platform.machine(),
                    "load_average_at_start": os.getloadavg()[0],
                    "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                    "environment": environment()}

    # 1. fit time, paper size (N = 1200, D = 8, E = 6, M = 65), and held-out error vs exact GP
    Xt, _, Ft = arm_data(rng, 500)
    X, Y, _ = arm_data(rng, 1200)
    fit_s, model = time_lgmff_fit(X, Y, 65, repeats=1 if quick else 3)
    result["fit_s"] = fit_s
    result["fit_iterations"] = model.n_iter_.tolist()
    err_lgmff = np.sqrt(np.mean((model.predict(Xt)[0] - Ft) ** 2, axis=0))

    # 2. growth with N, side by side with the exact GP (same data, same start, same iteration cap)
    Ns = [150, 300] if quick else [150, 300, 600, 1200]
    gp_max_iter = model.config.max_iter
    by_n = []
    for n in Ns:
        Xn, Yn = X[:n], Y[:n]
        t_lg, m_n = time_lgmff_fit(Xn, Yn, 65, repeats=1)
        e_lg = float(np.sqrt(np.mean((m_n.predict(Xt)[0] - Ft) ** 2)))
        t_gp, pred_gp = exact_gp_fit_predict(Xn, Yn, Xt, gp_max_iter)
        e_gp = float(np.sqrt(np.mean((pred_gp - Ft) ** 2)))
        by_n.append({"N": n, "lgmff_fit_s": t_lg, "gp_fit_s": t_gp, "lgmff_rmse": e_lg,
                     "gp_rmse": e_gp})
    result["by_N"] = by_n
    result["heldout_rmse_per_output_N1200"] = err_lgmff.tolist()

    # 3. compiled step (f_d: D = 6, U = 2, 6 outputs) and its Jacobian, growth with M
    Ms = [16, 65] if quick else [16, 32, 65, 128]
    reps = 2000 if quick else 5000
    by_m = []
    s0, u0 = probe_state()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for M in Ms:
            dyn = trained_dynamics(M, 1200)
            theta = dyn.parameters()
            f, jac, jac_su = step_functions(dyn)
            row = {"M": M, "n_params": int(dyn.n_params)}
            t0 = time.perf_counter()
            dyn.fit(X[:, :6], X[:, 6:], arm_next(X))
            row["fit_s_N1200"] = time.perf_counter() - t0
            row["step_us"], row["compile_s"] = compile_and_time(f, [s0, u0, theta], CFLAGS_FAST,
                                                                reps, work)
            row["step_us_O2"], _ = compile_and_time(f, [s0, u0, theta], CFLAGS_PLAIN, reps // 4,
                                                    work)
            row["jac_us"], row["jac_compile_s"] = compile_and_time(jac, [s0, u0, theta],
                                                                   CFLAGS_FAST, reps // 10, work)
            row["jac_su_us"], _ = compile_and_time(jac_su, [s0, u0, theta], CFLAGS_FAST,
                                                   reps // 10, work)
            row["vm_step_us"] = vm_time_us(f, [s0, u0, theta], 50 if quick else 200)
            row["vm_jac_us"] = vm_time_us(jac, [s0, u0, theta], 10 if quick else 40)
            row["vm_jac_su_us"] = vm_time_us(jac_su, [s0, u0, theta], 10 if quick else 40)
            row["side_by_side"] = side_by_side(dyn, jac_su, s0, u0, reps, 2 if quick else 3,
                                               work)
            row["native_step_us"] = row["side_by_side"]["native_step_us"]
            row["native_jac_su_us"] = row["side_by_side"]["native_jac_su_us"]
            by_m.append(row)
            if M == 65:  # 3-step rollout and its Jacobian in the 6 controls (one pMPC iteration)
                U0 = np.tile(u0, 3)
                for key, exact in (("rollout3_jac", True), ("rollout3_jac_su", False)):
                    roll = rollout_function(dyn, 3, exact)
                    result[key + "_us"], _ = compile_and_time(roll, [s0, U0, theta],
                                                              CFLAGS_FAST, reps // 20, work)
                    result["vm_" + key + "_us"] = vm_time_us(roll, [s0, U0, theta],
                                                             5 if quick else 20)
    result["by_M"] = by_m
    paper = next(r for r in by_m if r["M"] == 65)
    result["step_us"] = paper["step_us"]
    result["step_compile_flags"] = " ".join(CFLAGS_FAST)
    result["native_step_us"] = paper["native_step_us"]
    result["native_jac_su_us"] = paper["native_jac_su_us"]

    # 4. delta vs absolute targets on the same transitions: one-step and 3-step errors
    S, U = X[:, :6], X[:, 6:]
    S_next = arm_next(X) + 0.05 * (arm_next(X) - S).std(0) * rng.standard_normal(S.shape)
    targets_cmp = {}
    for targets in ("delta", "absolute"):
        dm = DynamicsModel(LAYOUT, n_features=65, seed=0, targets=targets,
                          include_noise=False).fit(S, U, S_next)
        # roll 3 steps from held-out states with held-out controls, compare to the true arm
        x = Xt[:, :6].copy()
        pred = np.hstack([x, np.zeros_like(x)])
        errs = []
        for _ in range(3):
            u = rng.uniform(-0.2, 0.2, (x.shape[0], 2))
            x = arm_next(np.hstack([x, u]))
            pred = dm.predict(pred, u)
            errs.append(float(np.sqrt(np.mean((pred[:, :6] - x) ** 2))))
        targets_cmp[targets] = {"rmse_step1": errs[0], "rmse_step3": errs[2]}
    result["targets"] = targets_cmp
    episodes = args.mixing_episodes if args.mixing_episodes is not None else (0 if quick else 8)
    if episodes > 0:
        result["targets_mixing"] = compare_targets_on_mixing(episodes, n_particles=100)

    # table
    print(f"LGM-FF fit, 6 outputs, N=1200, D=8, M=65 (hyperparameters learned): {fit_s:.3f} s "
          f"(target <= 2 s)")
    print(f"compiled f_d step, D=6 U=2 M=65 ({result['step_compile_flags']}): "
          f"{result['step_us']:.1f} us (target <= 50 us)")
    print("\n   N | LGM-FF fit s | exact GP fit s | LGM-FF rmse | exact GP rmse")
    for r in by_n:
        print(f"{r['N']:4d} | {r['lgmff_fit_s']:12.3f} | {r['gp_fit_s']:14.3f} | "
              f"{r['lgmff_rmse']:11.5f} | {r['gp_rmse']:13.5f}")
    print("\njac: d s_next / d(s, u) through the exact f_d; jac_su: through "
          "fd_function(theta_derivatives=False)")
    print("   M |   P (theta) | fit s N=1200 | step us | step us -O2 | jac us | jac_su us | "
          "VM step | VM jac | VM jac_su | gcc s")
    for r in by_m:
        print(f"{r['M']:4d} | {r['n_params']:11d} | {r['fit_s_N1200']:12.3f} | "
              f"{r['step_us']:7.1f} | {r['step_us_O2']:11.1f} | {r['jac_us']:6.0f} | "
              f"{r['jac_su_us']:9.0f} | {r['vm_step_us']:7.0f} | {r['vm_jac_us']:6.0f} | "
              f"{r['vm_jac_su_us']:9.0f} | {r['compile_s']:5.1f}")
    print("\nside by side, interleaved in this run (min of the rounds; load average beside "
          "each; native = csmbrl.control.fd_native)")
    print("   M | step us (load) | native step us (load) | x | jac_su us (load) | "
          "native jac_su us (load) | x")
    for r in by_m:
        b = r["side_by_side"]
        print(f"{r['M']:4d} | {b['step_us']:7.1f} ({b['loadavg_step_us']:.1f}) | "
              f"{b['native_step_us']:14.1f} ({b['loadavg_native_step_us']:.1f}) | "
              f"{b['step_speedup']:4.1f} | {b['jac_su_us']:9.0f} ({b['loadavg_jac_su_us']:.1f}) | "
              f"{b['native_jac_su_us']:16.1f} ({b['loadavg_native_jac_su_us']:.1f}) | "
              f"{b['jac_su_speedup']:4.1f}")
    print(f"3-step rollout + Jacobian in the 6 controls, M=65: compiled "
          f"{result['rollout3_jac_us']:.0f} us (exact f_d) vs {result['rollout3_jac_su_us']:.0f} "
          f"us (theta_derivatives=False); VM {result['vm_rollout3_jac_us']:.0f} vs "
          f"{result['vm_rollout3_jac_su_us']:.0f} us")
    print("\ntargets  | rmse 1 step | rmse 3 steps (mean and velocity entries)")
    for k, v in targets_cmp.items():
        print(f"{k:8s} | {v['rmse_step1']:11.5f} | {v['rmse_step3']:12.5f}")
    if "targets_mixing" in result:
        mix = result["targets_mixing"]
        print(f"\nmixing task ({mix['episodes']} random-control episodes, {mix['n_particles']} "
              f"particles, {mix['n_train']} training transitions), held-out one step:")
        for k in ("delta", "absolute"):
            print(f"{k:8s} | rmse sin/cos {mix[k]['rmse_pos']:.5f} | rmse vel "
                  f"{mix[k]['rmse_vel']:.5f}")
    result["load_average_at_end"] = os.getloadavg()[0]
    print(f"\nload average (1 min) at start {result['load_average_at_start']:.2f}, at end "
          f"{result['load_average_at_end']:.2f} on {os.cpu_count()} CPUs: timings scale with it")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
