"""Can the floor alone carry a clip? The whole-body (centroidal) dynamics of a reference.

Newton and Euler for the body as a whole: the net external force is F = m (a_com - g) and
the net external moment about the centre of mass is dL/dt (L: the angular momentum about
it). The floor is all that touches the body, so both must come from the parts on it (soles,
and for a crawl or a roll hands, knees, back):
  - with nothing on the floor (flight) F must be zero, whatever the limbs do;
  - otherwise F must push (F_z > 0), and its zero-moment point (ZMP: where on the floor the
    ground force's moment has no horizontal part) must lie inside the support polygon, the
    convex hull of the points on the floor.
A clip that breaks either cannot be followed exactly by any controller of this body, of
any torque: the simulated character must leave the reference (or be held by a root
force). Contact is judged generously (any point of a collision shape within
`contact_height_m` of the floor counts as on it: the captured run's stance soles hover
4-5 cm, docs/tracker.md, session 24), so that a hovering capture is not held against a
clip.

The centre of mass and the momentum come from MuJoCo on the humanoid's MJCF (the model Brax
simulates), the points that can touch the floor from the skeleton's collision shapes
(`core.character.kinematics.collider_low_points`); velocities are the clip's finite
differences (`Motion.qd`), accelerations their central differences again, at 30 fps.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

from core.character.kinematics import collider_low_points
from core.character.mjcf import HUMANOID_XML
from core.data.motion import Motion, linear_velocity


@dataclass(frozen=True)
class DynamicsConfig:
    """How contact and violations are judged."""

    contact_height_m: float = 0.06  # a shape's point this close to the floor is on it [m]
    force_tolerance_n: float = 100.0  # a residual force above this violates [N] (mg: 441)
    moment_tolerance_nm: float = 20.0  # a residual moment above this violates [N m] (the
    # weight 4.5 cm outside the support; the tracker's simulated motions stay under it)
    loaded_fraction: float = 0.5  # ZMP gaps are averaged over frames with F_z >= this x mg


@dataclass(frozen=True)
class ClipDynamics:
    """Per frame of a clip: what the floor would have to do for the body to move as captured."""

    force: np.ndarray  # (T, 3) [N] net external force m (a_com - g)
    moment: np.ndarray  # (T, 3) [N m] dL/dt about the centre of mass
    com: np.ndarray  # (T, 3) [m]
    zmp: np.ndarray  # (T, 2) [m] floor point of the ground force (NaN in flight or if F_z <= 0)
    support_gap: np.ndarray  # (T,) [m] ZMP's distance outside the support (0 inside; NaN in flight)
    in_flight: np.ndarray  # (T,) bool: no point within the contact height
    pulled: np.ndarray  # (T,) bool: something is down but F_z <= 0 (the floor would pull)

    @property
    def residual_force(self) -> np.ndarray:
        """(T,) [N] the force the floor cannot give: all of it in flight or when pulled."""
        return np.where(self.in_flight | self.pulled, np.linalg.norm(self.force, axis=1), 0.0)

    @property
    def residual_moment(self) -> np.ndarray:
        """(T,) [N m] the horizontal moment the floor cannot give: F_z times the ZMP's gap
        (well conditioned where F_z is small, unlike the gap itself), 0 in flight."""
        return np.nan_to_num(self.force[:, 2] * self.support_gap)


@cache
def physics_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(HUMANOID_XML))


def whole_body_trajectory(q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (T, 3) [m] and angular momentum about it (T, 3) [kg m^2/s] for
    MuJoCo-ordered q (T, 35), qd (T, 34)."""
    model = physics_model()
    data = mujoco.MjData(model)
    com, momentum = [], []
    for qt, qdt in zip(q, qd, strict=True):
        data.qpos[:], data.qvel[:] = qt, qdt
        # Only the stages the subtree momenta need, not a whole forward step's dynamics.
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        mujoco.mj_subtreeVel(model, data)
        com.append(data.subtree_com[1].copy())  # body 1 = pelvis: its subtree is the body
        momentum.append(data.subtree_angmom[1].copy())
    return np.array(com), np.array(momentum)


def distance_outside_hull(point: np.ndarray, points: np.ndarray) -> float:
    """Distance [m] from `point` (2,) to the convex hull of `points` (N, 2); 0 inside."""
    hull = _convex_hull(points)
    if len(hull) == 1:
        return float(np.linalg.norm(point - hull[0]))
    edges = np.roll(hull, -1, axis=0) - hull
    to_point = point - hull
    if len(hull) >= 3 and np.all(_cross(edges, to_point) >= 0.0):
        return 0.0  # left of every counter-clockwise edge
    along = np.clip(np.sum(to_point * edges, axis=1) / np.sum(edges * edges, axis=1), 0.0, 1.0)
    return float(np.min(np.linalg.norm(to_point - along[:, None] * edges, axis=1)))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise hull vertices (Andrew's monotone chain) of points (N, 2)."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) <= 2:
        return pts

    def chain(seq: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2 and _cross(out[-1] - out[-2], p - out[-2]) <= 0.0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(chain(pts) + chain(pts[::-1]))


def clip_dynamics(motion: Motion, config: DynamicsConfig = DynamicsConfig()) -> ClipDynamics:
    """The floor's required force, moment and ZMP for every frame of `motion` (floor at z = 0)."""
    model = physics_model()
    com, momentum = whole_body_trajectory(motion.q, motion.qd)
    points = collider_low_points(motion.link_pos, motion.link_rot)  # (T, P, 3)
    dt = 1.0 / motion.fps
    mass = float(model.body_subtreemass[1])
    force = mass * (linear_velocity(linear_velocity(com, dt), dt) - model.opt.gravity)
    moment = linear_velocity(momentum, dt)
    # Ground force F at p = (x, y, 0) plus a vertical free moment: (p - c) x F = dL/dt
    # in its horizontal components gives p (docs/data.md, "Forces the floor cannot give").
    with np.errstate(divide="ignore", invalid="ignore"):
        zmp = np.stack([com[:, 0] - (com[:, 2] * force[:, 0] + moment[:, 1]) / force[:, 2],
                        com[:, 1] + (moment[:, 0] - com[:, 2] * force[:, 1]) / force[:, 2]], 1)
    on_floor = points[..., 2] < config.contact_height_m  # (T, P)
    in_flight = ~on_floor.any(axis=1)
    pulled = ~in_flight & (force[:, 2] <= 0.0)
    zmp[in_flight | pulled] = np.nan
    gap = np.full(len(com), np.nan)
    for t in np.flatnonzero(~in_flight & ~pulled):
        gap[t] = distance_outside_hull(zmp[t], points[t][on_floor[t]][:, :2])
    return ClipDynamics(force, moment, com, zmp, gap, in_flight, pulled)


def summarize(dyn: ClipDynamics, config: DynamicsConfig = DynamicsConfig(),
              edge_frames: int = 2) -> dict[str, float]:
    """Shares and sizes of what the floor cannot give, leaving out `edge_frames` at each end
    (one-sided differences there)."""
    keep = slice(edge_frames, len(dyn.com) - edge_frames)
    force, moment = dyn.residual_force[keep], dyn.residual_moment[keep]
    model = physics_model()
    weight = float(model.body_subtreemass[1]) * -float(model.opt.gravity[2])
    loaded = dyn.force[keep, 2] >= config.loaded_fraction * weight
    gap = dyn.support_gap[keep][loaded & ~dyn.in_flight[keep]]
    return {
        "frames": len(force),
        "violating_share": float(np.mean((force > config.force_tolerance_n)
                                         | (moment > config.moment_tolerance_nm))),
        "residual_force_mean_n": float(np.mean(force)),
        "residual_moment_mean_nm": float(np.mean(moment)),
        "flight_frames": int(np.sum(dyn.in_flight[keep])),
        "pulled_frames": int(np.sum(dyn.pulled[keep])),
        "loaded_frames": len(gap),
        "zmp_gap_mean_m": float(np.mean(gap)) if len(gap) else 0.0,
        "zmp_gap_max_m": float(np.max(gap)) if len(gap) else 0.0,
    }
