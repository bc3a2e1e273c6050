"""Fingerprint of the compiled task scenes: a sha256 per numeric array of ``mujoco.MjModel``.

``python tests/data/scene_reference.py`` writes ``tests/data/scene_reference_mujoco-<version>.json``
from the scenes the current code builds with the installed MuJoCo (the committed files were
written by the code before the scenes moved to ``models/*.xml``, at commit faa628c: 4.2.0 with
the newest versions, 3.5.0 with .ci/lower-bounds.txt); ``--npz PATH`` also saves the arrays
themselves, to see which values differ. tests/test_scene_files.py compares the scenes built
now with the committed fingerprints, array by array.

A fingerprint (dict name -> str) holds, per case (task, n_particles, seed):

- every attribute of ``MjModel`` that is a numpy array, and every field of ``model.opt``,
  ``model.stat`` and ``model.vis``: sha256 of dtype, shape and bytes (bit-identical or not);
- the sizes (``nq``, ``nv``, ``nbody``, ... every int attribute, ``signature`` included);
- the names: per object type the list of ``mj_id2name`` (sha256 of the joined list, and its
  count), and the ``names``/``paths`` buffers.

``_meta`` records the MuJoCo version that compiled them: another version may compile the same
scene to other bits, so the bit-for-bit check is per version; :data:`STRUCTURE` is the part
that does not depend on the version (names, counts and the arrays the scene sets).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

logger = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / f"scene_reference_mujoco-{mujoco.__version__}.json"

#: fingerprint entries of what the scene itself sets: equal across MuJoCo 3.5.0 and 4.2.0
#: (the other arrays gain fields and change compiler-derived values between versions)
STRUCTURE: tuple[str, ...] = (
    "model_name", "size:nq", "size:nv", "size:nu", "size:na", "size:nbody", "size:njnt",
    "size:ngeom", "size:nsite", "size:ncam", "size:nlight", "size:nmesh", "size:nmat",
    "size:ntex", "size:nsensor", "size:nsensordata", "size:neq", "size:ntendon", "size:nkey",
    *(f"array:{n}" for n in (
        "geom_size", "geom_pos", "geom_quat", "geom_type", "geom_friction", "geom_solref",
        "geom_solimp", "geom_rgba", "geom_contype", "geom_conaffinity", "body_pos",
        "body_quat", "body_mass", "body_inertia", "body_parentid", "jnt_type", "jnt_axis",
        "jnt_range", "qpos0", "dof_damping", "site_pos", "site_size", "cam_pos", "cam_quat",
        "light_pos", "light_dir", "actuator_gainprm", "actuator_biasprm",
        "actuator_ctrlrange", "sensor_type", "opt.timestep")),
)

#: (task, n_particles (None: the task's default), seed) of the recorded scenes
CASES: tuple[tuple[str, int | None, int], ...] = (
    ("mixing", 900, 0), ("mixing", 900, 1), ("mixing", 100, 0), ("mixing", 100, 1),
    ("scooping", None, 0), ("scooping", None, 1),
)

# object types whose names are recorded (those the scenes have, and the ones they must not)
_NAMED = ("BODY", "JOINT", "GEOM", "SITE", "CAMERA", "LIGHT", "MESH", "TEXTURE", "MATERIAL",
          "PAIR", "EXCLUDE", "EQUALITY", "TENDON", "ACTUATOR", "SENSOR", "NUMERIC", "TEXT",
          "TUPLE", "KEY")


def case_key(task: str, n_particles: int | None, seed: int) -> str:
    """``"mixing-900-seed0"``: the JSON key of a case."""
    return f"{task}-{'default' if n_particles is None else n_particles}-seed{seed}"


def build_model(task: str, n_particles: int | None, seed: int) -> mujoco.MjModel:
    """The compiled scene of ``<Task>Config(n_particles=...).build(seed)``, as the envs build it."""
    from csmbrl.envs.mixing import MixingConfig
    from csmbrl.envs.scooping import ScoopingConfig

    config_class = {"mixing": MixingConfig, "scooping": ScoopingConfig}[task]
    kwargs = {} if n_particles is None else {"n_particles": n_particles}
    return config_class(**kwargs).build(seed).spec.compile()


def _digest(value: Any) -> str:
    if isinstance(value, bytes):
        return "bytes:" + hashlib.sha256(value).hexdigest()
    a = np.ascontiguousarray(value)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _struct_fields(obj: Any) -> dict[str, Any]:
    out = {}
    for name in dir(obj):
        if name.startswith("_"):
            continue
        value = getattr(obj, name)
        if isinstance(value, (int, float, bool, np.ndarray)):
            out[name] = value
    return out


def arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every numpy-array attribute of ``model`` and of its opt/stat/vis structs, by name."""
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
    for struct in ("opt", "stat"):
        for name, value in _struct_fields(getattr(model, struct)).items():
            out[f"{struct}.{name}"] = np.array(value)
    for group in ("global_", "quality", "headlight", "map", "scale", "rgba"):
        for name, value in _struct_fields(getattr(model.vis, group)).items():
            out[f"vis.{group}.{name}"] = np.array(value)
    return out


def names(model: mujoco.MjModel) -> dict[str, list[str | None]]:
    """Per object type, the names of its objects in id order (``mj_id2name``)."""
    out = {}
    sizes = {"BODY": model.nbody, "JOINT": model.njnt, "GEOM": model.ngeom, "SITE": model.nsite,
             "CAMERA": model.ncam, "LIGHT": model.nlight, "MESH": model.nmesh,
             "TEXTURE": model.ntex, "MATERIAL": model.nmat, "PAIR": model.npair,
             "EXCLUDE": model.nexclude, "EQUALITY": model.neq, "TENDON": model.ntendon,
             "ACTUATOR": model.nu, "SENSOR": model.nsensor, "NUMERIC": model.nnumeric,
             "TEXT": model.ntext, "TUPLE": model.ntuple, "KEY": model.nkey}
    for kind in _NAMED:
        obj = getattr(mujoco.mjtObj, f"mjOBJ_{kind}")
        out[kind] = [mujoco.mj_id2name(model, obj, i) for i in range(sizes[kind])]
    return out


def fingerprint(model: mujoco.MjModel) -> dict[str, str]:
    """name -> digest (arrays, buffers, names) or decimal value (sizes) of a compiled model."""
    out: dict[str, str] = {}
    for name, value in sorted(arrays(model).items()):
        out[f"array:{name}"] = _digest(value)
    for name in dir(model):
        value = getattr(model, name)
        if not name.startswith("_") and isinstance(value, int) and not isinstance(value, bool):
            out[f"size:{name}"] = str(value)
    out["bytes:names"] = _digest(model.names)
    out["bytes:paths"] = _digest(model.paths)
    out["model_name"] = model.names.split(b"\0", 1)[0].decode()
    for kind, listed in names(model).items():
        out[f"names:{kind}"] = f"{len(listed)}:" + _digest(
            "\n".join("<None>" if n is None else n for n in listed).encode())
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REFERENCE, help="JSON to write")
    parser.add_argument("--npz", type=Path, default=None, help="also save the arrays here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result: dict[str, dict[str, str]] = {"_meta": {"mujoco": mujoco.__version__}}
    dump: dict[str, np.ndarray] = {}
    for case in CASES:
        model = build_model(*case)
        key = case_key(*case)
        result[key] = fingerprint(model)
        if args.npz is not None:
            dump.update({f"{key}/{n}": v for n, v in arrays(model).items()})
            dump.update({f"{key}/names:{k}": np.array(["<None>" if n is None else n for n in v])
                         for k, v in names(model).items()})
        logger.info("%s: %d entries", key, len(result[key]))
    args.out.write_text(json.dumps(result, indent=0, sort_keys=True) + "\n")
    logger.info("wrote %s", args.out)
    if args.npz is not None:
        np.savez_compressed(args.npz, **dump)
        logger.info("wrote %s", args.npz)


if __name__ == "__main__":
    main()
