"""Algorithm 1 of the paper: model-based RL with one-step-ahead planning.

Modules
-------
The paper's tasks behind one interface (``tasks``; the torque-controlled ones that need a
compensation, ``torque_tasks``), the composed run settings (``config``:
``MBRLConfig``, the three settings of Sec. V-B.2), the contact-safe controller that a robot
driver also uses (``controller``), the loop itself (``mbrl``), per-trial results on disk with
resume (``results``, ``replay``) and the run folder's lock (``runlock``).

Layer
-----
Imports the model and control layers, the envs and the kinematics.
"""
