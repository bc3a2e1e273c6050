"""The task scenes built from models/*.xml with the arm attached from robots/*.urdf.

The compiled scenes are bit-identical to those the code built before the scenes moved into
the MJCF files: tests/data/scene_reference_mujoco-<version>.json holds a sha256 of every
numeric array of the compiled ``mujoco.MjModel``, its sizes and its names (mixing with 900 and
100 particles, scooping with its default 300, seeds 0 and 1), written by the code before the
move with MuJoCo 4.2.0 and 3.5.0 (the newest and the lowest allowed versions) by

    python tests/data/scene_reference.py

Under a recorded version every entry must be equal; under any other, the names, the counts and
the arrays the scene sets (``STRUCTURE``, equal across the recorded versions) must be.

The other tests check that the files open alone (MuJoCo's viewer), show the default config's
bowls, and that an edit of a file reaches the env.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from csmbrl.envs.mixing import MixingConfig
from csmbrl.envs.scene import attach_arm, load_scene_spec, load_urdf_spec
from csmbrl.envs.scooping import ScoopingConfig
from csmbrl.resources import PROJECT_SCENES, scene_mjcf

pytestmark = pytest.mark.mujoco

DATA = Path(__file__).resolve().parent / "data"


def _reference_module():
    spec = importlib.util.spec_from_file_location("scene_reference", DATA / "scene_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("scene_reference", module)
    spec.loader.exec_module(module)
    return module


REF = _reference_module()
RECORDED = {ref["_meta"]["mujoco"]: ref for ref in
            (json.loads(p.read_text()) for p in sorted(DATA.glob("scene_reference_mujoco-*.json")))}
NEWEST = max(RECORDED, key=lambda v: tuple(int(x) for x in v.split(".")))


@pytest.mark.parametrize("case", REF.CASES, ids=[REF.case_key(*c) for c in REF.CASES])
def test_compiled_scene_is_bit_identical_to_the_recorded_one(case: tuple) -> None:
    got = REF.fingerprint(REF.build_model(*case))
    if mujoco.__version__ in RECORDED:  # every entry: arrays, opt/stat/vis, sizes, names
        expected = RECORDED[mujoco.__version__][REF.case_key(*case)]
        keys = sorted(expected)
    else:  # another MuJoCo compiles other bits: what the scene itself sets
        expected = RECORDED[NEWEST][REF.case_key(*case)]
        keys = list(REF.STRUCTURE)
    differ = [k for k in keys if got.get(k) != expected[k]]
    assert not differ, f"{len(differ)} entries differ: {differ}"


def test_the_version_independent_part_is_equal_across_recorded_versions() -> None:
    assert len(RECORDED) >= 2, sorted(RECORDED)
    for case in REF.CASES:
        key = REF.case_key(*case)
        for version, ref in RECORDED.items():
            differ = [k for k in REF.STRUCTURE if ref[key][k] != RECORDED[NEWEST][key][k]]
            assert not differ, (version, key, differ)


def test_reference_covers_the_arrays_and_names() -> None:
    entry = RECORDED[NEWEST]["mixing-900-seed0"]
    for key in ("array:body_pos", "array:body_mass", "array:geom_size", "array:geom_friction",
                "array:geom_solref", "array:jnt_range", "array:actuator_gainprm",
                "array:sensor_type", "array:site_size", "array:cam_pos", "array:light_pos",
                "array:opt.timestep", "array:vis.global_.offwidth", "size:nbody", "size:ngeom",
                "names:BODY", "names:GEOM", "bytes:names"):
        assert key in entry, key
    assert entry["size:nbody"] == str(1 + 6 + 1 + 900)  # world, arm, bowl, particles
    assert entry["model_name"] == "mixing_arm"


@pytest.mark.parametrize("name", PROJECT_SCENES)
def test_scene_file_opens_alone(name: str) -> None:
    """``python -m mujoco.viewer --mjcf=models/<name>.xml`` loads what this loads."""
    model = mujoco.MjModel.from_xml_path(str(scene_mjcf(name)))
    assert model.ncam == 1 and model.nlight == 2 and model.nbody > 1
    assert model.geom("ground").id == 0
    spec = load_scene_spec(scene_mjcf(name))
    assert spec.frame("arm_mount") is not None
    for cls in ("bowl", "bowl_guard", "bowl_pedestal", "particle", "ft_sensor"):
        assert spec.find_default(cls) is not None, cls


@pytest.mark.parametrize("config", [MixingConfig(), ScoopingConfig()], ids=PROJECT_SCENES)
def test_scene_file_shows_the_default_configs_bowls(config) -> None:
    """The bowls and the camera pose written in the file are those the default config builds
    (to the 6 digits written), so the viewer shows the env's scene."""
    parts = config.build(0)
    built = parts.spec.compile()
    shown = mujoco.MjModel.from_xml_path(str(config.scene))
    for name in parts.bowls:
        body = shown.body(name).id
        assert np.allclose(shown.body_pos[body], built.body(name).pos, atol=1e-6), name
        geoms = [g for g in range(shown.ngeom) if shown.geom_bodyid[g] == body]
        assert len(geoms) == len([g for g in range(built.ngeom) if built.geom_bodyid[g]
                                  == built.body(name).id and "_guard" not in built.geom(g).name])
        for g in geoms:
            geom, other = shown.geom(g), built.geom(shown.geom(g).name)
            for field in ("size", "pos", "quat", "type", "rgba", "friction", "contype"):
                assert np.allclose(getattr(geom, field), getattr(other, field), atol=1e-6), (
                    geom.name, field)
    assert np.allclose(shown.cam_pos[0], built.cam_pos[0], atol=1e-6)
    assert np.allclose(shown.cam_quat[0], built.cam_quat[0], atol=1e-6)


def test_edits_of_the_scene_file_reach_the_env(tmp_path: Path) -> None:
    text = scene_mjcf("mixing").read_text()
    edits = {
        '<light name="key" pos="0.5 -1 2"': '<light name="key" pos="0.7 -1 2.5"',
        '<geom friction="0.5 0.005 0.0001" rgba="0.75 0.75 0.8 0.5"/>':
            '<geom friction="0.5 0.01 0.0001" rgba="0.1 0.2 0.3 1" solimp="0.8 0.9 0.002"/>',
        'rgba="0.9 0.6 0.2 1"': 'rgba="0.2 0.6 0.9 1"',
        'fovy="45"': 'fovy="60"',
        '<geom name="bowl_floor"':
            '<site name="bowl_mark" pos="0 0 0.3"/>\n<geom name="bowl_floor"',
    }
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "mixing.xml"
    path.write_text(text)
    base = MixingConfig(n_particles=20).build(0).spec.compile()
    edited = MixingConfig(n_particles=20, scene_path=str(path)).build(0).spec.compile()
    np.testing.assert_array_equal(edited.light("key").pos, [0.7, -1, 2.5])
    np.testing.assert_array_equal(edited.cam_fovy, [60.0])
    wall = edited.geom("bowl_wall5")
    np.testing.assert_allclose(wall.rgba, [0.1, 0.2, 0.3, 1.0])
    # the config still decides the first friction coefficient and the sizes
    np.testing.assert_array_equal(wall.friction, [0.5, 0.01, 0.0001])
    np.testing.assert_array_equal(wall.size, base.geom("bowl_wall5").size)
    np.testing.assert_allclose(wall.solimp[:3], [0.8, 0.9, 0.002])
    np.testing.assert_allclose(edited.geom("particle3_geom").rgba, [0.2, 0.6, 0.9, 1.0])
    assert edited.site("bowl_mark").bodyid == edited.body("bowl").id
    # everything else as before: same bodies in the same order, same arm
    assert edited.nbody == base.nbody and edited.ngeom == base.ngeom
    np.testing.assert_array_equal(edited.body_pos, base.body_pos)


def test_config_sizes_the_bowl_and_the_particles() -> None:
    small = MixingConfig(n_particles=100, particle_diameter=0.02, bowl_diameter=0.3)
    model = small.build(0).spec.compile()
    parts = small.build(0)
    bowl = parts.bowls["bowl"]
    assert math.isclose(model.geom("bowl_floor").size[0], bowl.radius + bowl.wall_thickness)
    assert math.isclose(2 * model.geom("bowl_wall0").size[2], bowl.wall_height)
    np.testing.assert_array_equal(model.geom("particle99_geom").size, [0.01, 0, 0])
    assert math.isclose(model.body("particle0").mass[0], small.particles.mass)
    assert model.body("particle99").id == model.nbody - 1


def test_scene_build_emits_no_mujoco_warning() -> None:
    """The arm is attached with a temporary prefix: MuJoCo warns about an empty one."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ScoopingConfig(n_particles=5).build(0).spec.compile()


def _scene(tmp_path: Path, mount: str = '<frame name="arm_mount"/>', bowl: bool = True) -> Path:
    body = '<body name="bowl"><geom name="bowl_floor" size="0.1 0.01" type="cylinder"/></body>'
    path = tmp_path / "scene.xml"
    path.write_text(f'<mujoco><worldbody><geom name="ground" type="plane" size="1 1 0.1"/>'
                    f'<camera name="overview"/>{mount}{body if bowl else ""}</worldbody></mujoco>')
    return path


@pytest.mark.parametrize("mount", ['<frame name="arm_mount" pos="0 0 0.1"/>',
                                   '<frame name="arm_mount" euler="0 0 30"/>',
                                   '<frame name="elsewhere"/>'])
def test_arm_mount_must_be_the_world_frame(tmp_path: Path, mount: str) -> None:
    with pytest.raises(ValueError, match="arm_mount"):
        MixingConfig(n_particles=3, scene_path=str(_scene(tmp_path, mount))).build(0)


def test_scene_without_the_bowl_or_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no bowl body 'bowl'"):
        MixingConfig(n_particles=3, scene_path=str(_scene(tmp_path, bowl=False))).build(0)
    with pytest.raises(ValueError, match="scene file not found"):
        MixingConfig(scene_path=str(tmp_path / "missing.xml")).build(0)
    with pytest.raises(ValueError, match="ships no scene"):
        scene_mjcf("stirring")


def test_a_minimal_scene_file_builds_with_mujocos_defaults(tmp_path: Path) -> None:
    """Classes the file lacks fall back to MuJoCo's defaults."""
    model = MixingConfig(n_particles=3, scene_path=str(_scene(tmp_path))).build(0).spec.compile()
    assert model.geom("particle0_geom").type == mujoco.mjtGeom.mjGEOM_SPHERE
    assert model.body("base_link").id == 1 and model.body("bowl").id == 7


def test_urdf_meshes_keep_their_names_when_attached(tmp_path: Path) -> None:
    (tmp_path / "meshes").mkdir()
    cube = [f"v {x} {y} {z}" for x in (0, 0.1) for y in (0, 0.1) for z in (0, 0.1)]
    faces = ["f 1 2 4", "f 1 4 3", "f 5 7 8", "f 5 8 6", "f 1 5 6", "f 1 6 2",
             "f 3 4 8", "f 3 8 7", "f 1 3 7", "f 1 7 5", "f 2 6 8", "f 2 8 4"]
    (tmp_path / "meshes" / "cube.obj").write_text("\n".join(cube + faces) + "\n")
    inertial = ('<inertial><mass value="1"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" '
                'ixz="0" iyz="0"/></inertial>')
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        f'<robot name="arm"><link name="world"/><link name="base">{inertial}<collision><geometry>'
        '<mesh filename="meshes/cube.obj"/></geometry></collision></link>'
        '<joint name="fix" type="fixed"><parent link="world"/><child link="base"/></joint>'
        '</robot>')
    alone = load_urdf_spec(urdf).compile()
    scene = load_scene_spec(_scene(tmp_path))
    attach_arm(scene, load_urdf_spec(urdf))
    model = scene.compile()
    assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, 0) == "cube"
    assert model.body("base").geomnum[0] == 1  # the URDF's name, no attach prefix
    np.testing.assert_array_equal(model.mesh_vert, alone.mesh_vert)
