"""What the robot has learnt: the LGM-FF dynamics and its moment-matched propagation.

Fastfood random Fourier features (``features``; Le et al. 2013) and Bayesian linear regression
on them with hyperparameters by the log marginal likelihood (``lgmff``, paper Eqs. 1-4);
analytic moment matching of a Gaussian input through that model (``moments``, Eqs. 5-7) and
its numpy twin (``moments_numpy``); the state layout s = [mu; diag Sigma] (``layout``, Eq. 8);
the deterministic reformulated dynamics s' = f_d(s, u) as CasADi Functions (``fd``, Eq. 9) and
the fitted model that provides them (``dynamics``), its first step from per-solve constants
(``first_step``), the calibration of predicted variances (``calibration``) and the fingerprint
that ties a theta to its model (``fingerprint``). Imports numpy, scipy and CasADi only: no
MuJoCo, no envs.
"""
