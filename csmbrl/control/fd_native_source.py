"""Hand-structured C of f_d (paper Eq. 9) and its (s, u) Jacobian, for ``csmbrl.control.fd_native``.

Maths: those of ``csmbrl.model.moments`` (one output, z = [mu; u], var (D,)), evaluated per
output i = 0..D-1 with theta_i = ``MomentParams.pack`` block i:

    m = W z + b,  s = (W_v o W_v) var,  c, sn = cos m, sin m,  e = exp(-s/2)
    per pair p = (i <= j), row by row, j contiguous:
        S_p = sum_k var_k W_ik W_jk,  h_p = (s_i + s_j)/2,  E+-_p = exp(+-S_p - h_p)
        tau_p = E+_p A_p + E-_p B_p,  A_p = cos(m_i - m_j) gp_p + sin(m_j - m_i) ka_p,
        B_p = cos(m_i + m_j) gm_p + sin(m_i + m_j) ks_p,   quad = sum_p tau_p / M
    mean = y_mean + f_bar,  var = fmax(quad - f_bar^2, 0),  cov_i = var_i (W_v' g)_i

and the hand-written Jacobian of ``moments.moment_jacobian_expressions`` (row and column sums
of the pair terms accumulated in the same pass). The pair loop is one dense, vectorisable loop
per row i (``#pragma omp simd``; E+-_p = e_i e_j exp(+-S_p) from one range reduction of S_p),
the symmetric half only; the parameters stay an input, so a retrained model reuses the library.

Contract: the C follows CasADi's external-function API (``casadi.external``): ``<name>``
(s (2D,), u (U,), theta (P,)) -> s_next (2D,); ``jac_<name>`` -> d s_next / d s (2D, 2D),
d s_next / d u (2D, U), d s_next / d theta (2D, P, structurally zero, as
``fd_function(theta_derivatives=False)``); ``<name>_lin`` -> (s_next, jac_s, jac_u) as
``build_fd_linearization``.
"""

from __future__ import annotations

__all__ = ["fd_native_source"]

_HEAD = r"""
#include <math.h>
#include <string.h>
#define casadi_real double
#define casadi_int long long int
#define EXPORT __attribute__((visibility("default")))
#define D %(D)d
#define U %(U)d
#define DZ (D + U)
#define M %(M)d
#define NP (M * (M + 1) / 2)
#define P1 %(P1)d
#define P (D * P1 + D)
#define DELTA %(delta)d
#define NOISE %(noise)d
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) /* gcc's target_clones */
#define CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

/* exp(x) = 2^n p(r), x = n ln2 + r, |r| <= ln2/2, p the degree-13 Taylor polynomial
   (truncation < 1e-17 relative); branch-free so that the pair loops vectorise. 2^n as two
   factors keeps both exponents normal down to the subnormal range; x < -745.2 gives 0, x > 709
   is read as 709 (every argument here is <= 0 up to round-off: |S_p| <= h_p). */
static inline __attribute__((always_inline)) double nexp(double x) {
  double xc = x < -746.0 ? -746.0 : x;
  xc = xc > 709.0 ? 709.0 : xc;
  const double magic = 6755399441055744.0; /* 1.5 * 2^52: adding it rounds to an integer */
  double big = xc * 1.4426950408889634 + magic;
  double kd = big - magic;
  unsigned long long bits, b1, b2; /* unsigned: logical shifts, which SSE2 has */
  double f1, f2;
  memcpy(&bits, &big, 8);  /* a bit cast (a union would not vectorise) */
  unsigned long long n = bits - 0x4338000000000000ULL + 2048; /* n + 2048 >= 0 */
  unsigned long long n1 = n >> 1, n2 = n - n1;  /* (n1 - 1024) + (n2 - 1024) = n */
  b1 = (n1 - 1) << 52;
  b2 = (n2 - 1) << 52;
  memcpy(&f1, &b1, 8);
  memcpy(&f2, &b2, 8);
  double r = (xc - kd * 6.93147180369123816490e-01) - kd * 1.90821492927058770002e-10;
  double p = 1.0 / 6227020800.0;
  p = p * r + 1.0 / 479001600.0; p = p * r + 1.0 / 39916800.0; p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0; p = p * r + 1.0 / 40320.0; p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0; p = p * r + 1.0 / 120.0; p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0; p = p * r + 0.5; p = p * r + 1.0; p = p * r + 1.0;
  return p * f1 * f2; /* a NaN x gives a NaN p, hence NaN */
}

static double ramp(double x) { return (x > 0) + 0.5 * (x == 0); }

/* sin and cos of x, |x| <= 1e5: x = k pi/2 + r (pi/2 in three parts, exact products for
   |k| < 2^20), |r| <= pi/4, odd / even Taylor polynomials to degree 15 / 16 (truncation
   < 5e-17), the quadrant from the bits of k; branch-free so that the loop vectorises. */
static inline __attribute__((always_inline)) void nsincos(double x, double* sp, double* cp) {
  const double magic = 6755399441055744.0;
  double big = x * 0.63661977236758134308 + magic;
  double kd = big - magic;
  double r = ((x - kd * 1.57079632673412561417e+00) - kd * 6.07710050630396597660e-11)
             - kd * 2.02226624879595063154e-21;
  double q = r * r;
  double sr = r * (1.0 + q * (-1.0 / 6 + q * (1.0 / 120 + q * (-1.0 / 5040 + q * (1.0 / 362880
              + q * (-1.0 / 39916800 + q * (1.0 / 6227020800.0
              + q * (-1.0 / 1307674368000.0))))))));
  double cr = 1.0 + q * (-0.5 + q * (1.0 / 24 + q * (-1.0 / 720 + q * (1.0 / 40320
              + q * (-1.0 / 3628800 + q * (1.0 / 479001600 + q * (-1.0 / 87178291200.0
              + q * (1.0 / 20922789888000.0))))))));
  unsigned long long bits;
  memcpy(&bits, &big, 8);
  unsigned long long k = bits & 3;  /* k mod 4 (two's complement) */
  double s1 = (k & 1) ? cr : sr, c1 = (k & 1) ? sr : cr;
  *sp = (k & 2) ? -s1 : s1;
  *cp = ((k + 1) & 2) ? -c1 : c1;
}

/* Output o: m, s, e, c, sn, g, fs into work (7 M), returns f_bar; th = theta_o. */
CLONES static double first_moments(const double* z, const double* var, const double* th,
                                   double* wk) {
  const double* W = th;
  const double *b = th + M * DZ, *wc = b + M, *ws = wc + M;
  double *c = wk, *sn = wk + M, *s = wk + 2 * M, *e = wk + 3 * M, *g = wk + 4 * M;
  double *fs = wk + 5 * M, *mm = wk + 6 * M;
  const double rM = sqrt((double)M);
  double fbar = 0, mmax = 0;
  for (int m = 0; m < M; ++m) { mm[m] = b[m]; s[m] = 0; }
  for (int k = 0; k < DZ; ++k)
    for (int m = 0; m < M; ++m) mm[m] += W[m + M * k] * z[k];
  for (int k = 0; k < D; ++k)
    for (int m = 0; m < M; ++m) s[m] += W[m + M * k] * W[m + M * k] * var[k];
  for (int m = 0; m < M; ++m) {
    double a = fabs(mm[m]);
    mmax = a > mmax ? a : mmax;
  }
  if (mmax <= 1e5) {
#pragma omp simd
    for (int m = 0; m < M; ++m) {
      double sv, cv;
      nsincos(mm[m], &sv, &cv);
      sn[m] = sv; c[m] = cv;
    }
  } else {  /* a huge phase: the C library's reduction (a NaN one stays NaN above) */
    for (int m = 0; m < M; ++m) { c[m] = cos(mm[m]); sn[m] = sin(mm[m]); }
  }
  for (int m = 0; m < M; ++m) e[m] = nexp(-s[m] / 2);
#pragma omp simd reduction(+:fbar)
  for (int m = 0; m < M; ++m) {
    fbar += wc[m] * e[m] * c[m] + ws[m] * e[m] * sn[m];
    g[m] = e[m] * (ws[m] * c[m] - wc[m] * sn[m]) / rM;
    fs[m] = -e[m] * (wc[m] * c[m] + ws[m] * sn[m]) / (2 * rM);
  }
  return fbar / rM;
}
"""

_EXP_PAIR = r"""
/* ep, em = exp(-h) exp(+-S) for |S| <= h <= 700, from a = exp(-h) = e_i e_j: one range
   reduction S = n ln2 + r, exp(+-r) = C(r) +- S(r) (the even and odd degree-13 Taylor parts,
   truncation < 1e-17 relative), 2^+-n from the bits (a statement macro: it vectorises). */
#define EXP_PAIR(S, a, ep, em)                                                               \
  do {                                                                                       \
    double big_ = (S) * 1.4426950408889634 + 6755399441055744.0;                             \
    double kd_ = big_ - 6755399441055744.0;                                                  \
    double r_ = ((S) - kd_ * 6.93147180369123816490e-01) - kd_ * 1.90821492927058770002e-10; \
    double q_ = r_ * r_;                                                                     \
    double ev_ = 1.0 + q_ * (1.0 / 2 + q_ * (1.0 / 24 + q_ * (1.0 / 720 + q_ * (1.0 / 40320   \
                 + q_ * (1.0 / 3628800 + q_ * (1.0 / 479001600))))));                          \
    double od_ = r_ * (1.0 + q_ * (1.0 / 6 + q_ * (1.0 / 120 + q_ * (1.0 / 5040               \
                 + q_ * (1.0 / 362880 + q_ * (1.0 / 39916800 + q_ * (1.0 / 6227020800.0)))))));\
    unsigned long long b_, bp_, bm_;                                                         \
    double fp_, fm_;                                                                         \
    memcpy(&b_, &big_, 8);                                                                   \
    b_ -= 0x4338000000000000ULL; /* n, two's complement */                                   \
    bp_ = (b_ + 1023) << 52;                                                                 \
    bm_ = (1023 - b_) << 52;                                                                 \
    memcpy(&fp_, &bp_, 8);                                                                   \
    memcpy(&fm_, &bm_, 8);                                                                   \
    ep = ((a) * fp_) * (ev_ + od_);                                                          \
    em = ((a) * fm_) * (ev_ - od_);                                                          \
  } while (0)
/* rows whose h may pass 700 (a huge variance), or any s < 0 (a negative variance, outside
   |S| <= h), take exp(+-S - h) separately */
#define EXP_TWO(S, a, ep, em)                                                                \
  do {                                                                                       \
    double h_ = (hi + s[j]) / 2;                                                             \
    ep = nexp((S) - h_);                                                                     \
    em = nexp(-(S) - h_);                                                                    \
  } while (0)
"""

_VALUE_LOOP = r"""
#pragma omp simd reduction(+:acc)
      for (int j = i; j < M; ++j) {
        double S = %(S_expr)s, ep, em;
        EXPS(S, ei * e[j], ep, em);
        double cc = ci * c[j], ss = si * sn[j], cs = ci * sn[j], sc = si * c[j];
        double EA = ep * ((cc + ss) * gpi[j] + (cs - sc) * kai[j]);
        double EB = em * ((cc - ss) * gmi[j] + (cs + sc) * ksi[j]);
        acc += EA + EB;
      }
"""

_VALUE = r"""
/* quad = <Q, Gamma> (module docstring) over the pairs of output o, row by row. */
CLONES static double pair_quad(const double* var, const double* th, const double* wk) {
  const double* W = th;
  const double* gp = th + M * DZ + 3 * M + 1;
  const double *ka = gp + NP, *gm = ka + NP, *ks = gm + NP;
  const double *c = wk, *sn = wk + M, *s = wk + 2 * M, *e = wk + 3 * M;
  double quad = 0, smax = 0, smin = 0;
  int off = 0;
  for (int k = 0; k < M; ++k) {
    smax = s[k] > smax ? s[k] : smax;
    smin = s[k] < smin ? s[k] : smin;
  }
  for (int i = 0; i < M; ++i) {
    %(ws_decl)s
    const double ci = c[i], si = sn[i], hi = s[i], ei = e[i];
    const double *gpi = gp + off - i, *kai = ka + off - i, *gmi = gm + off - i, *ksi = ks + off - i;
    double acc = 0;
    if (hi + smax <= 1400 && smin >= 0) {
#define EXPS EXP_PAIR
%(value_loop)s
#undef EXPS
    } else {
#define EXPS EXP_TWO
%(value_loop)s
#undef EXPS
    }
    quad += acc;
    off += M - i;
  }
  return quad / M;
}
"""

_JAC_LOOP = r"""
#pragma omp simd reduction(+:rm, rs%(t_list)s)
      for (int j = i; j < M; ++j) {
        double S = %(S_expr)s, ep, em;
        EXPS(S, ei * e[j], ep, em);
        double cc = ci * c[j], ss = si * sn[j], cs = ci * sn[j], sc = si * c[j];
        double cos_d = cc + ss, sin_d = cs - sc, cos_s = cc - ss, sin_s = cs + sc;
        double EA = ep * (cos_d * gpi[j] + sin_d * kai[j]);
        double EB = em * (cos_s * gmi[j] + sin_s * ksi[j]);
        double up = ep * (sin_d * gpi[j] - cos_d * kai[j]);
        double um = em * (cos_s * ksi[j] - sin_s * gmi[j]);
        double tau = EA + EB, sig = EA - EB;
        rm += up + um; rs += tau;
        dq_dm[j] += um - up; dq_ds[j] += tau;
        %(t_acc)s
      }
"""

_JAC = r"""
/* quad and its derivatives in m (dq_dm, M), s (dq_ds, M) and var through S (dq_dvs, D),
   the row sums in registers, the column sums in arrays indexed by j (no gather). */
CLONES static double pair_quad_jac(const double* var, const double* th, double* wk) {
  const double* W = th;
  const double* gp = th + M * DZ + 3 * M + 1;
  const double *ka = gp + NP, *gm = ka + NP, *ks = gm + NP;
  const double *c = wk, *sn = wk + M, *s = wk + 2 * M, *e = wk + 3 * M;
  double *dq_dm = wk + 6 * M, *dq_ds = wk + 7 * M, *dq_dvs = wk + 8 * M;
  double quad = 0, smax = 0, smin = 0;
  int off = 0;
  for (int k = 0; k < M; ++k) {
    dq_dm[k] = dq_ds[k] = 0;
    smax = s[k] > smax ? s[k] : smax;
    smin = s[k] < smin ? s[k] : smin;
  }
  for (int k = 0; k < D; ++k) dq_dvs[k] = 0;
  for (int i = 0; i < M; ++i) {
    %(ws_decl)s
    const double ci = c[i], si = sn[i], hi = s[i], ei = e[i];
    const double *gpi = gp + off - i, *kai = ka + off - i, *gmi = gm + off - i, *ksi = ks + off - i;
    double rm = 0, rs = 0%(t_decl)s;
    if (hi + smax <= 1400 && smin >= 0) {
#define EXPS EXP_PAIR
%(jac_loop)s
#undef EXPS
    } else {
#define EXPS EXP_TWO
%(jac_loop)s
#undef EXPS
    }
    quad += rs;
    dq_dm[i] += rm;
    dq_ds[i] += rs;
    %(t_fold)s
    off += M - i;
  }
  for (int k = 0; k < M; ++k) { dq_dm[k] /= M; dq_ds[k] /= -2.0 * M; }
  for (int k = 0; k < D; ++k) dq_dvs[k] /= M;
  return quad / M;
}
"""

_STEP = r"""
/* Output o of f_d: value (mu_next, var_next), and with jm, jv the rows (2D + U) of their
   Jacobian in [z (DZ); var (D)] (the derivation of moments.moment_jacobian_expressions). */
static void output_step(int o, const double* z, const double* var, const double* theta,
                        double* mu_next, double* var_next, double* jm, double* jv, double* wk) {
  const double* th = theta + (long)o * P1;
  const double* W = th;
  const double y_mean = th[M * DZ + 3 * M];
  double fbar = first_moments(z, var, th, wk);
  double quad = jm ? pair_quad_jac(var, th, wk) : pair_quad(var, th, wk);
  const double *g = wk + 4 * M, *fs = wk + 5 * M;
  double gw = 0; /* (W_v' g)_o, Stein's E[grad f] of input o */
  for (int m = 0; m < M; ++m) gw += W[m + M * o] * g[m];
  double vo_pre = quad - fbar * fbar;
  double vo = fmax(vo_pre, 0);
  double pre = DELTA ? var[o] + vo + 2 * var[o] * gw : vo;
  if (NOISE) pre += theta[D * P1 + o];
  *mu_next = (DELTA ? z[o] : 0) + y_mean + fbar;
  *var_next = fmax(pre, 0);
  if (!jm) return;
  const double *dq_dm = wk + 6 * M, *dq_ds = wk + 7 * M, *dq_dvs = wk + 8 * M;
  const double r = ramp(vo_pre), rp = ramp(pre);
  for (int l = 0; l < DZ + D; ++l) {
    double dmean = 0, dvar = 0, dcov = 0;
    if (l < DZ) {
      for (int m = 0; m < M; ++m) {
        double wml = W[m + M * l];
        dmean += wml * g[m];
        dvar += wml * r * (dq_dm[m] - 2 * fbar * g[m]);
        dcov += W[m + M * o] * 2 * fs[m] * wml;
      }
    } else {
      int k = l - DZ;
      for (int m = 0; m < M; ++m) {
        double w2 = W[m + M * k] * W[m + M * k];
        dmean += w2 * fs[m];
        dvar += w2 * r * (dq_ds[m] - 2 * fbar * fs[m]);
        dcov += W[m + M * o] * (-g[m] / 2) * w2;
      }
      dvar += r * dq_dvs[k];
    }
    double dpre = dvar;
    if (DELTA) {
      dpre += 2 * var[o] * dcov;
      if (l == DZ + o) dpre += 1 + 2 * gw;
      if (l == o) dmean += 1;
    }
    jm[l] = dmean;
    jv[l] = rp * dpre;
  }
}

/* all outputs; js (2D, 2D) and ju (2D, U) column-major, or NULL for the value alone */
static void step_all(const double** arg, double* s_next, double* js, double* ju, double* wk) {
  const double *s = arg[0], *u = arg[1], *theta = arg[2];
  double z[DZ], jm[DZ + D], jv[DZ + D];
  for (int k = 0; k < D; ++k) z[k] = s[k];
  for (int k = 0; k < U; ++k) z[D + k] = u[k];
  for (int o = 0; o < D; ++o) {
    output_step(o, z, s + D, theta, s_next + o, s_next + D + o, js ? jm : 0, js ? jv : 0, wk);
    if (!js) continue;
    for (int k = 0; k < D; ++k) {
      js[o + 2 * D * k] = jm[k]; js[D + o + 2 * D * k] = jv[k];
      js[o + 2 * D * (D + k)] = jm[DZ + k]; js[D + o + 2 * D * (D + k)] = jv[DZ + k];
    }
    for (int k = 0; k < U; ++k) {
      ju[o + 2 * D * k] = jm[D + k]; ju[D + o + 2 * D * k] = jv[D + k];
    }
  }
}
"""

_API = r"""
static const casadi_int sp_s[3] = {2 * D, 1, 1}, sp_u[3] = {U, 1, 1}, sp_th[3] = {P, 1, 1};
static const casadi_int sp_js[3] = {2 * D, 2 * D, 1}, sp_ju[3] = {2 * D, U, 1};
static casadi_int sp_jt[3 + P];  /* (2D, P) with no nonzero: colind all 0 */
static const casadi_int* sp_jtheta(void) {
  if (!sp_jt[0]) { memset(sp_jt, 0, sizeof sp_jt); sp_jt[1] = P; sp_jt[0] = 2 * D; }
  return sp_jt;
}
#define WORK_W (9 * M + D)
#define API(NAME, NIN, NOUT)                                                                  \
  EXPORT casadi_int NAME##_n_in(void) { return NIN; }                                         \
  EXPORT casadi_int NAME##_n_out(void) { return NOUT; }                                       \
  EXPORT int NAME##_work(casadi_int* a, casadi_int* r, casadi_int* iw, casadi_int* w) {       \
    if (a) *a = NIN; if (r) *r = NOUT; if (iw) *iw = 0; if (w) *w = WORK_W; return 0; }       \
  EXPORT void NAME##_incref(void) {}                                                          \
  EXPORT void NAME##_decref(void) {}                                                          \
  EXPORT int NAME##_checkout(void) { return 0; }                                              \
  EXPORT void NAME##_release(int mem) { (void)mem; }

static const char* in3(casadi_int i) { return i == 0 ? "s" : i == 1 ? "u" : i == 2 ? "theta" : 0; }
static const casadi_int* spin3(casadi_int i) {
  return i == 0 ? sp_s : i == 1 ? sp_u : i == 2 ? sp_th : i == 3 ? sp_s : 0;
}

API(%(name)s, 3, 1)
EXPORT const char* %(name)s_name_in(casadi_int i) { return in3(i); }
EXPORT const char* %(name)s_name_out(casadi_int i) { return i == 0 ? "s_next" : 0; }
EXPORT const casadi_int* %(name)s_sparsity_in(casadi_int i) { return spin3(i); }
EXPORT const casadi_int* %(name)s_sparsity_out(casadi_int i) { return i == 0 ? sp_s : 0; }
EXPORT int %(name)s(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
                    int mem) {
  (void)iw; (void)mem;
  step_all(arg, res[0], 0, 0, w);
  return 0;
}

API(jac_%(name)s, 4, 3)
EXPORT const char* jac_%(name)s_name_in(casadi_int i) { return i == 3 ? "out_s_next" : in3(i); }
EXPORT const char* jac_%(name)s_name_out(casadi_int i) {
  return i == 0 ? "jac_s_next_s" : i == 1 ? "jac_s_next_u" : i == 2 ? "jac_s_next_theta" : 0;
}
EXPORT const casadi_int* jac_%(name)s_sparsity_in(casadi_int i) { return spin3(i); }
EXPORT const casadi_int* jac_%(name)s_sparsity_out(casadi_int i) {
  return i == 0 ? sp_js : i == 1 ? sp_ju : i == 2 ? sp_jtheta() : 0;
}
EXPORT int jac_%(name)s(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                        casadi_real* w, int mem) {
  double s_next[2 * D], js[4 * D * D], ju[2 * D * U];
  (void)iw; (void)mem;
  step_all(arg, s_next, js, ju, w);
  if (res[0]) memcpy(res[0], js, sizeof js);
  if (res[1]) memcpy(res[1], ju, sizeof ju);
  return 0;
}

API(%(name)s_lin, 3, 3)
EXPORT const char* %(name)s_lin_name_in(casadi_int i) { return in3(i); }
EXPORT const char* %(name)s_lin_name_out(casadi_int i) {
  return i == 0 ? "s_next" : i == 1 ? "jac_s" : i == 2 ? "jac_u" : 0;
}
EXPORT const casadi_int* %(name)s_lin_sparsity_in(casadi_int i) { return spin3(i); }
EXPORT const casadi_int* %(name)s_lin_sparsity_out(casadi_int i) {
  return i == 0 ? sp_s : i == 1 ? sp_js : i == 2 ? sp_ju : 0;
}
EXPORT int %(name)s_lin(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                        casadi_real* w, int mem) {
  double s_next[2 * D], js[4 * D * D], ju[2 * D * U];
  (void)iw; (void)mem;
  step_all(arg, s_next, js, ju, w);
  if (res[0]) memcpy(res[0], s_next, sizeof s_next);
  if (res[1]) memcpy(res[1], js, sizeof js);
  if (res[2]) memcpy(res[2], ju, sizeof ju);
  return 0;
}
"""


def fd_native_source(D: int, U: int, M: int, delta: bool, include_noise: bool,
                     name: str = "f_d_native") -> str:
    """C source (str) of ``name``, ``jac_<name>`` and ``<name>_lin`` (module docstring) for a
    layout with D state-mean entries, U controls and M frequencies; ``delta``: delta targets
    (else absolute), ``include_noise``: sigma_n^2 added to the variances."""
    for label, v in (("D", D), ("U", U), ("M", M)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{label} must be an int >= 1, got {v!r}")
    if not name.isidentifier():
        raise ValueError(f"name must be a C identifier, got {name!r}")
    P1 = M * (D + U) + 3 * M + 1 + 2 * M * (M + 1)  # moments.n_params_per_output(M, D + U)
    # the D products with the uncertain inputs' columns, unrolled (D is a compile-time size)
    ws_decl = " ".join(f"const double w{k} = W[i + M * {k}] * var[{k}];" for k in range(D))
    fill = {
        "D": D, "U": U, "M": M, "P1": P1, "delta": int(delta), "noise": int(include_noise),
        "name": name, "ws_decl": ws_decl,
        "S_expr": " + ".join(f"w{k} * W[j + M * {k}]" for k in range(D)),
        "t_decl": "".join(f", t{k} = 0" for k in range(D)),
        "t_list": "".join(f", t{k}" for k in range(D)),
        "t_acc": " ".join(f"t{k} += sig * W[j + M * {k}];" for k in range(D)),
        "t_fold": " ".join(f"dq_dvs[{k}] += W[i + M * {k}] * t{k};" for k in range(D)),
    }
    fill["value_loop"] = _VALUE_LOOP % fill
    fill["jac_loop"] = _JAC_LOOP % fill
    return "".join(part % fill for part in (_HEAD, _EXP_PAIR, _VALUE, _JAC, _STEP, _API))
