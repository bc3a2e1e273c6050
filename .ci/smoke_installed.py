"""Smoke test of an installed (non-editable) csmbrl, run from outside the source tree.

.ci/run calls it with the fresh venv's ``python -I`` (no PYTHONPATH, no script folder on
sys.path), so it imports the wheel's copy: load_robot, gym.make and the shipped package data
(robots/*.urdf as csmbrl/robots/, models/*.xml as csmbrl/models/).
"""

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import csmbrl
from csmbrl.envs.mixing import MixingConfig
from csmbrl.envs.scooping import ScoopingConfig
from csmbrl.resources import PROJECT_ROBOTS, PROJECT_SCENES, robot_urdf, scene_mjcf

source_tree = Path(sys.argv[1]).resolve()
where = Path(csmbrl.__file__).resolve()
if source_tree in where.parents:
    sys.exit(f"csmbrl imported from the source tree ({where}), not from the installed wheel")
package = where.parent
for name in PROJECT_ROBOTS:
    path = robot_urdf(name)
    assert path.parent == package / "robots" and source_tree not in path.parents, path
    robot = csmbrl.load_robot(name)
    assert robot.nq in (2, 4), robot
for name in PROJECT_SCENES:
    path = scene_mjcf(name)
    assert path.parent == package / "models" and source_tree not in path.parents, path
for config in (MixingConfig(n_particles=5), ScoopingConfig(n_particles=5)):
    # the env builds its scene from the installed scene file and URDF
    assert config.scene.parent == package / "models", config.scene
    assert config.urdf.parent == package / "robots", config.urdf
    assert config.build(0).spec.compile().nbody > 5
env = gym.make("csmbrl/Mixing-v0", n_particles=20)
obs, _ = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
assert np.all(np.isfinite(obs)), obs
env.close()
print(f"installed csmbrl {csmbrl.__version__} at {where.parent}: load_robot {PROJECT_ROBOTS}, "
      f"scenes {PROJECT_SCENES}, gym.make('csmbrl/Mixing-v0') ok")
