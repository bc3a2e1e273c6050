"""The probabilistic MPC (paper Eq. 10) with its uncertainty-aware control limits.

The pose loss through forward kinematics (``losses``, Eq. 15); the scaling Ks and translating
Kt limits (``limits``, Eqs. 11-14), the compensation they may be centred on
(``compensation``) and the measured-force factor on them (``force_safety``, beyond the paper);
the horizon's predicted states and their Gauss-Newton
linearisation (``horizon``); the pMPC (``pmpc``) with its settings (``pmpc_config``), its NLP
built once with parameters (``pmpc_nlp``), the acceptance of a solve's outcome and the braking
fallback (``acceptance``) and its result (``plan``); the solver registry (``solvers``) and the
solvers built from it (``backends``), csmbrl's Gauss-Newton SQP with its evaluation budget and
deadline (``sqp``), Ipopt's Gauss-Newton callbacks (``gn_callbacks``), C code generation
(``codegen``), f_d as hand-structured C (``fd_native``, its source from ``fd_native_source``)
and zero-copy calls (``fastcall``). Imports the model layer and the kinematics
below it: no MuJoCo, no envs.
"""
