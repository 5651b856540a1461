"""The humanoid model: sizes, mass, height, the MJCF file, and forward kinematics checked
against pybullet (the original URDF), MuJoCo and Brax."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from core.character.kinematics import collider_z_extent, forward_kinematics, joint_quats
from core.character.mjcf import STANDING_ROOT_HEIGHT, load_brax, load_mujoco, mjcf_xml
from core.character.skeleton import SKELETON
from core.data.deepmimic import (
    CLIP_FILES,
    pybullet_motion_dir,
    read_clip,
    spherical_links,
)
from core.data.retarget import pose_to_q
from core.rotations import quat_conj, quat_mul, quat_to_rotvec


def standing_q() -> np.ndarray:
    q = np.zeros(SKELETON.q_size)
    q[2], q[3] = STANDING_ROOT_HEIGHT, 1.0
    return q


def sample_poses(frames_per_clip: int = 7):
    """(clip name, raw frames (n, 44), q (n, 35)) for evenly spaced frames of every clip."""
    for name, rel in CLIP_FILES.items():
        frames = np.array(json.loads((pybullet_motion_dir() / rel).read_text())["Frames"])
        kf = read_clip(name)
        idx = np.linspace(0, len(frames) - 1, frames_per_clip).astype(int)
        q = pose_to_q(kf.root_pos[idx], kf.root_quat[idx], kf.joint_quats[idx],
                      kf.hinge_angles[idx])
        yield name, frames[idx], q


def test_sizes_mass_and_height():
    assert (SKELETON.q_size, SKELETON.qd_size, SKELETON.act_size) == (35, 34, 28)
    assert SKELETON.num_links == 13
    assert SKELETON.total_mass == pytest.approx(45.0, abs=0.5)
    pos, rot = forward_kinematics(standing_q())
    low, high = collider_z_extent(pos, rot)
    assert low.min() == pytest.approx(0.0, abs=1e-3)  # soles on the floor
    assert high.max() - low.min() == pytest.approx(1.62, abs=0.05)


def test_committed_mjcf_is_generated_from_the_table():
    from core.character.mjcf import HUMANOID_XML

    assert HUMANOID_XML.read_text() == mjcf_xml()


def test_mujoco_model_matches_the_table_and_has_real_inertia():
    model = load_mujoco()
    assert (model.nq, model.nv, model.nu) == (35, 34, 28)
    names = [model.body(i).name for i in range(1, model.nbody)]
    assert tuple(names) == SKELETON.names
    np.testing.assert_allclose(model.body_mass[1:].sum(), SKELETON.total_mass)
    # Inertia follows the shapes: the chest is a solid 14 kg sphere of radius 0.11 m.
    chest = model.body("chest")
    np.testing.assert_allclose(chest.inertia, 0.4 * 14.0 * 0.11**2, rtol=1e-6)
    # ...and no body has the URDF's placeholder unit-ish inertia of 0.1 (scaled).
    assert np.all(model.body_inertia[1:] < 0.08)
    # Every link collides with the floor, no link with another.
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    for g in range(model.ngeom):
        if g != floor:
            assert model.geom_contype[g] & model.geom_conaffinity[floor]
            assert not model.geom_contype[g] & model.geom_conaffinity[g]
    bodies_with_geoms = {int(model.geom_bodyid[g]) for g in range(model.ngeom) if g != floor}
    assert bodies_with_geoms == set(range(1, model.nbody))


def test_actuators_carry_deepmimic_gains():
    model = load_mujoco()
    kp, kd, limit = SKELETON.hinge_gains
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], kp)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -kp)
    np.testing.assert_allclose(model.dof_damping[6:], kd)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], limit)
    chest = SKELETON.links[SKELETON.index("chest")]
    assert (chest.kp, chest.kd) == (1000, 100)
    assert model.actuator_trnid[:, 0].tolist() == list(range(1, 29))  # hinge j drives joint j


def fk_errors_against_pybullet(frames_per_clip: int) -> tuple[float, float, int]:
    """Largest link position [m] and rotation [rad] error of our FK against pybullet's."""
    from core.character.pybullet_reference import pybullet_link_frames

    pos_error, rot_error, count = 0.0, 0.0, 0
    for _, frames, q in sample_poses(frames_per_clip):
        pos, rot = forward_kinematics(q)
        pb_pos, pb_rot = pybullet_link_frames(frames)
        pos_error = max(pos_error, float(np.linalg.norm(pb_pos - pos, axis=-1).max()))
        rel = quat_to_rotvec(quat_mul(pb_rot, quat_conj(rot)))
        rot_error = max(rot_error, float(np.linalg.norm(rel, axis=-1).max()))
        count += len(frames)
    return pos_error, rot_error, count


def test_forward_kinematics_matches_pybullet_on_clip_frames():
    pytest.importorskip("pybullet")
    pos_error, rot_error, frames_checked = fk_errors_against_pybullet(frames_per_clip=10)
    assert frames_checked >= 100
    assert pos_error < 0.005
    assert rot_error < 1e-4


def test_spherical_decomposition_reproduces_clip_rotations():
    worst = 0.0
    for name in CLIP_FILES:
        kf = read_clip(name)
        q = pose_to_q(kf.root_pos, kf.root_quat, kf.joint_quats, kf.hinge_angles)
        local = joint_quats(q)
        for k, link in enumerate(spherical_links()):
            ours = local[SKELETON.index(link)]
            error = quat_to_rotvec(quat_mul(ours, quat_conj(kf.joint_quats[:, k])))
            worst = max(worst, float(np.linalg.norm(error, axis=-1).max()))
    assert worst < 1e-4


def test_forward_kinematics_matches_mujoco_and_brax():
    from brax import kinematics

    q = np.concatenate([q for _, _, q in sample_poses(frames_per_clip=2)])
    rng = np.random.default_rng(0)
    q[:, 7:] += rng.normal(scale=0.5, size=q[:, 7:].shape)  # beyond the clips' poses
    pos, rot = forward_kinematics(q)
    model = load_mujoco()
    data = mujoco.MjData(model)
    system = load_brax()
    brax_fk = jax.jit(lambda qq: kinematics.forward(system, qq, jnp.zeros(34))[0])
    for n in range(len(q)):
        data.qpos[:] = q[n]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.xpos[1:], pos[n], atol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(data.xquat[1:] * rot[n], axis=-1)), 1.0,
                                   atol=1e-9)
        x = brax_fk(jnp.asarray(q[n], jnp.float32))
        np.testing.assert_allclose(np.asarray(x.pos), pos[n], atol=2e-5)
        np.testing.assert_allclose(np.abs(np.sum(np.asarray(x.rot) * rot[n], axis=-1)), 1.0,
                                   atol=1e-5)


def test_jax_forward_kinematics_jits_and_matches_numpy():
    q = standing_q()
    q[7:] = np.linspace(-1, 1, 28)
    pos, rot = forward_kinematics(q)
    jpos, jrot = jax.jit(forward_kinematics)(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(np.asarray(jpos), pos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jrot), rot, atol=1e-5)
