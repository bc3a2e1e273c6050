"""MuJoCo's solver and contact settings of a task scene (``mjOption`` and per-geom solref).

:class:`SimulationConfig` holds them with defaults tuned for ~1000 resting spheres and writes
them into a built scene once, in :meth:`SimulationConfig.apply` (csmbrl.envs.scene builds the
scene, csmbrl.envs.task_config calls it last).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import mujoco

from csmbrl.checks import is_real

__all__ = ["SimulationConfig", "check_positive"]

_SOLVERS = {"pgs": mujoco.mjtSolver.mjSOL_PGS, "cg": mujoco.mjtSolver.mjSOL_CG,
            "newton": mujoco.mjtSolver.mjSOL_NEWTON}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT}


def check_positive(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a positive finite real number."""
    if not (is_real(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class SimulationConfig:
    """MuJoCo solver settings (``mjOption``); defaults tuned for ~1000 resting spheres.

    The contact time constant solref[0] = 0.02 s needs timestep <= solref/2 (MuJoCo's rule for
    a critically damped contact spring to be resolved), so timestep <= 0.01 s.
    """

    timestep: float = 0.005  # h (s), physics step; the env step dt is an integer multiple
    solver: str = "cg"  # constraint solver: "cg" (fastest stable for big piles), "newton", "pgs"
    iterations: int = 20  # maximum solver iterations per physics step
    settle_iterations: int = 50  # iterations while a poured pile settles (impacts need more)
    ls_iterations: int = 10  # maximum line-search iterations (Newton / CG)
    tolerance: float = 1e-6  # solver early-termination tolerance (relative cost improvement)
    cone: str = "pyramidal"  # friction cone approximation
    integrator: str = "implicitfast"  # implicit in the actuator damping kv, so stiff kv is stable
    noslip_iterations: int = 0  # extra no-slip iterations (0: off; costly for 900 spheres)
    islands: bool = False  # constraint-island discovery; a pile is one island: pure overhead
    contact_timeconst: float = 0.02  # solref[0] (s), contact spring time constant
    contact_dampratio: float = 1.0  # solref[1], contact damping ratio (1 = critical)
    particle_condim: int = 3  # contact dimension of particle-particle pairs: 3 (sliding
    # friction) or 1 (frictionless); pairs with the tool and the bowl keep condim 3 (MuJoCo
    # takes the larger condim of the two geoms)
    sleep: bool = False  # MuJoCo's sleeping of islands at rest (needs island discovery)
    sleep_tolerance: float = 1e-3  # velocity below which an island may sleep (MuJoCo's default)

    def __post_init__(self) -> None:
        check_positive("timestep", self.timestep)
        check_positive("tolerance", self.tolerance)
        check_positive("contact_timeconst", self.contact_timeconst)
        check_positive("contact_dampratio", self.contact_dampratio)
        if self.solver not in _SOLVERS:
            raise ValueError(f"solver must be one of {sorted(_SOLVERS)}, got {self.solver!r}")
        if self.cone not in _CONES:
            raise ValueError(f"cone must be one of {sorted(_CONES)}, got {self.cone!r}")
        if self.integrator not in _INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {sorted(_INTEGRATORS)}, got {self.integrator!r}")
        for name in ("iterations", "settle_iterations", "ls_iterations"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        if not isinstance(self.islands, bool):
            raise TypeError(f"islands must be a bool, got {self.islands!r}")
        if not isinstance(self.noslip_iterations, int) or self.noslip_iterations < 0:
            raise ValueError(
                f"noslip_iterations must be an int >= 0, got {self.noslip_iterations!r}")
        if self.particle_condim not in (1, 3) or isinstance(self.particle_condim, bool):
            raise ValueError(f"particle_condim must be 1 or 3, got {self.particle_condim!r}")
        if not isinstance(self.sleep, bool):
            raise TypeError(f"sleep must be a bool, got {self.sleep!r}")
        check_positive("sleep_tolerance", self.sleep_tolerance)
        if self.timestep > self.contact_timeconst / 2:
            raise ValueError(
                f"timestep {self.timestep} s exceeds contact_timeconst/2 = "
                f"{self.contact_timeconst / 2} s: contacts would not be resolved")

    def apply(self, spec: mujoco.MjSpec, particle_geoms: Iterable[str] = ()) -> None:
        """Write these settings into ``spec.option`` and the contact settings into every geom
        of ``spec`` (call it once the scene is complete: the one place they are set).

        Contacts: solref = (contact_timeconst, contact_dampratio) on each geom (MuJoCo mixes
        the two geoms' solref of a contact; equal values give these); condim
        ``particle_condim`` on the geoms named in ``particle_geoms``.
        """
        solref = [self.contact_timeconst, self.contact_dampratio]
        for geom in spec.geoms:
            geom.solref = solref
        for name in particle_geoms:
            spec.geom(name).condim = self.particle_condim
        opt = spec.option
        opt.timestep = self.timestep
        opt.solver = _SOLVERS[self.solver]
        opt.iterations = self.iterations
        opt.ls_iterations = self.ls_iterations
        opt.tolerance = self.tolerance
        opt.cone = _CONES[self.cone]
        opt.integrator = _INTEGRATORS[self.integrator]
        opt.noslip_iterations = self.noslip_iterations
        island = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
        # sleeping works on constraint islands, so it turns island discovery on
        opt.disableflags = (opt.disableflags & ~island) if (self.islands or self.sleep) \
            else (opt.disableflags | island)
        sleep = int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        opt.enableflags = (opt.enableflags | sleep) if self.sleep else (opt.enableflags & ~sleep)
        opt.sleep_tolerance = self.sleep_tolerance
