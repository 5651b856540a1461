"""Independent forward kinematics from pybullet, for checking ours (tests and bench only).

pybullet loads DeepMimic's original URDF (y-up, globalScaling 0.25), is posed with raw clip
frames and reports its link frames, which we turn into our +Z-up frame. pybullet is a
build-time and check-time dependency only: nothing at run time imports this module.
"""

from __future__ import annotations

import numpy as np

from core.character.skeleton import SKELETON
from core.data.deepmimic import CLIP_JOINTS, Y_UP_TO_Z_UP
from core.rotations import quat_conj, quat_mul, quat_normalize

_TO_Z_UP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)


def _xyzw(wxyz: np.ndarray) -> list[float]:
    # Clip quaternions are not all unit length (one backflip frame is 0.96): pybullet would
    # use them unnormalised and scale its link offsets, so normalise as our reader does.
    w, x, y, z = quat_normalize(np.asarray(wxyz, dtype=np.float64))
    return [x, y, z, w]


def pybullet_link_frames(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Link origins (n, 13, 3) [m] and rotations (n, 13, 4) wxyz, in our frame, for raw
    DeepMimic frames (n, 44)."""
    import pybullet
    import pybullet_data

    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(f"{pybullet_data.getDataPath()}/humanoid/humanoid.urdf",
                                 globalScaling=0.25, physicsClientId=client)
        index = {pybullet.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
                 for j in range(pybullet.getNumJoints(body, physicsClientId=client))}
        positions, rotations = [], []
        for frame in frames:
            pybullet.resetBasePositionAndOrientation(body, frame[1:4], _xyzw(frame[4:8]),
                                                     physicsClientId=client)
            col = 8
            for joint, size in CLIP_JOINTS:
                values = frame[col:col + size]
                col += size
                if size == 4:
                    pybullet.resetJointStateMultiDof(body, index[joint], _xyzw(values),
                                                     physicsClientId=client)
                else:
                    pybullet.resetJointState(body, index[joint], values[0],
                                             physicsClientId=client)
            for link in SKELETON.links:
                if link.parent is None:
                    pos, orn = pybullet.getBasePositionAndOrientation(body,
                                                                      physicsClientId=client)
                else:  # the URDF link frame (index 4, 5) sits at the joint, like ours
                    state = pybullet.getLinkState(body, index[link.source_joint],
                                                  computeForwardKinematics=True,
                                                  physicsClientId=client)
                    pos, orn = state[4], state[5]
                positions.append(_TO_Z_UP @ np.array(pos))
                rotations.append(np.array([orn[3], *orn[:3]]))
    finally:
        pybullet.disconnect(client)
    n = len(frames)
    rot = np.array(rotations).reshape(n, SKELETON.num_links, 4)
    c = np.broadcast_to(Y_UP_TO_Z_UP, rot.shape)
    rot = quat_normalize(quat_mul(quat_mul(c, rot), quat_conj(c)))
    return np.array(positions).reshape(n, SKELETON.num_links, 3), rot
