"""Writes the humanoid's MJCF from the skeleton table and loads it into MuJoCo and Brax.

`python -m core.character.mjcf` regenerates `humanoid.xml`; `--check` fails if the committed
file is stale. PD control is split in two so the simulator can integrate it stably:
the stiffness is a MuJoCo `position` actuator (torque = kp * (target - q), clipped to the
DeepMimic torque limit) and the damping kd is *joint damping*, which both MuJoCo's Euler
integrator and Brax's generalized pipeline integrate implicitly. Explicit kd would be unstable
on the light feet and hands at 480 Hz (kd / inertia * dt >> 2 for a 1 kg foot).
Brax integrates damping implicitly only with its exact mass-matrix inverse, so the file sets
Brax's `matrix_inv_iterations` to 0. Two more settings came from the drop test
(tests/test_physics.py): a small armature on every hinge (rotor inertia, which stops the 1 kg
feet chattering against the floor under kp = 400) and stiffer contacts (solref time constant
5 ms instead of 20 ms: a 0.3 m drop sinks 0.2 mm instead of 3 cm at 480 Hz; never below two
physics steps, see `contact_solref`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from xml.sax.saxutils import quoteattr

from core.character.skeleton import SKELETON, Geom, Link, Skeleton

HUMANOID_XML = Path(__file__).with_name("humanoid.xml")
PHYSICS_TIMESTEP = 1.0 / 240.0  # [s]; 8 substeps per 30 Hz control (paper: 480 Hz; see
# docs/physics.md for why half that rate)
STANDING_ROOT_HEIGHT = 0.8815  # [m] pelvis height with all angles zero and soles on the floor

HINGE_ARMATURE = 0.01  # [kg m^2] rotor inertia added to every hinge, for stability
# Brax's generalized pipeline solves contacts and limits with projected gradient descent,
# unrolled for reverse mode: MuJoCo's default of 100 iterations made a gradient cost 3.8 s per
# simulated second at 240 Hz, 32 iterations 1.5 s; fewer (Brax's humanoid uses 8) let a
# dropped humanoid sink 2-3 cm into the floor and topple (docs/physics.md).
SOLVER_ITERATIONS = 32
CONTACT_TIME_CONSTANT = 0.005  # [s] MuJoCo solref[0] at 480 Hz; never below 2 physics steps
CONTACT_DAMPING_RATIO = 1.0  # MuJoCo solref[1]

# Collision filtering: the body's geoms touch the floor and the thrown box, not each other;
# the box touches both.
BODY_CONTYPE, BODY_CONAFFINITY = 2, 1
FLOOR_CONTYPE, FLOOR_CONAFFINITY = 1, 2
PROJECTILE_CONTYPE, PROJECTILE_CONAFFINITY = 1, 3

# The perturbation of the paper: a 2 kg box, 0.2 m on a side, thrown at the character.
PROJECTILE_HALF_SIZE = 0.1  # [m]
PROJECTILE_MASS = 2.0  # [kg]


def _fmt(values) -> str:
    return " ".join(f"{v + 0.0:.6g}" for v in values)  # + 0.0 turns -0 into 0


def _geom_xml(link: Link, k: int, geom: Geom) -> str:
    name = quoteattr(f"{link.name}_{geom.kind}{k}")
    common = f'name={name} mass="{geom.mass:g}"'
    if geom.kind == "sphere":
        return f'<geom {common} type="sphere" pos="{_fmt(geom.pos)}" size="{_fmt(geom.size)}"/>'
    if geom.kind == "capsule":
        radius, half = geom.size
        x, y, z = geom.pos
        ends = (x, y, z + half, x, y, z - half)
        return f'<geom {common} type="capsule" fromto="{_fmt(ends)}" size="{radius:.6g}"/>'
    if geom.kind == "box":
        return f'<geom {common} type="box" pos="{_fmt(geom.pos)}" size="{_fmt(geom.size)}"/>'
    raise ValueError(f"unknown geom kind {geom.kind!r}")


def _joints_xml(link: Link) -> list[str]:
    if link.axes == "free":
        return [f'<freejoint name="{link.name}"/>']
    out = []
    for axis, letter in zip(link.hinge_axes, link.axes.lstrip("-"), strict=False):
        name = link.name if link.dof == 1 else f"{link.name}_{letter.lower()}"
        limit = ""
        if link.joint_range is not None:
            limit = f' limited="true" range="{_fmt(link.joint_range)}"'
        out.append(f'<joint name="{name}" type="hinge" axis="{_fmt(axis)}" '
                   f'damping="{link.kd:g}" armature="{HINGE_ARMATURE:g}"{limit}/>')
    return out


def _body_xml(skeleton: Skeleton, index: int, depth: int) -> list[str]:
    link = skeleton.links[index]
    pad = "  " * depth
    pos = (0.0, 0.0, STANDING_ROOT_HEIGHT) if link.parent is None else link.offset
    lines = [f'{pad}<body name="{link.name}" pos="{_fmt(pos)}">']
    lines += [f"{pad}  {j}" for j in _joints_xml(link)]
    lines += [f"{pad}  {_geom_xml(link, k, g)}" for k, g in enumerate(link.geoms)]
    for child, parent in enumerate(skeleton.parents):
        if parent == index:
            lines += _body_xml(skeleton, child, depth + 1)
    lines.append(f"{pad}</body>")
    return lines


def _actuators_xml(skeleton: Skeleton, force_limited: bool) -> list[str]:
    limited = "true" if force_limited else "false"
    out = []
    for link in skeleton.links:
        for letter in link.axes.lstrip("-") if link.dof else ():
            joint = link.name if link.dof == 1 else f"{link.name}_{letter.lower()}"
            out.append(f'    <position name="{joint}" joint="{joint}" kp="{link.kp:g}" '
                       f'forcelimited="{limited}" forcerange="{-link.torque_limit:g} '
                       f'{link.torque_limit:g}"/>')
    return out


def contact_solref(timestep: float) -> tuple[float, float]:
    """Contact stiffness for a physics step: 5 ms, or two steps if that is longer (a time
    constant under two steps makes the contact solver unstable)."""
    return (max(CONTACT_TIME_CONSTANT, 2.0 * timestep), CONTACT_DAMPING_RATIO)


def _projectile_xml() -> list[str]:
    h = PROJECTILE_HALF_SIZE
    return [
        '    <body name="projectile" pos="50 50 1000">',  # parked (simulator.PARKED_PROJECTILE_Q)
        '      <freejoint name="projectile"/>',
        f'      <geom name="projectile" type="box" size="{h:g} {h:g} {h:g}" '
        f'mass="{PROJECTILE_MASS:g}" contype="{PROJECTILE_CONTYPE}" '
        f'conaffinity="{PROJECTILE_CONAFFINITY}"/>',
        "    </body>",
    ]


def mjcf_xml(skeleton: Skeleton = SKELETON, timestep: float = PHYSICS_TIMESTEP,
             projectile: bool = False, solver_iterations: int = SOLVER_ITERATIONS,
             force_limited: bool = True) -> str:
    """The humanoid's MJCF document (generated; see the module docstring).

    With `projectile`, a free 2 kg box body follows the humanoid (its q / qd come after the
    humanoid's 35 / 34), for the perturbation experiments. Without `force_limited` the
    actuators' stiffness torques are not clipped, for a simulator that limits the whole PD
    torque itself (`SimConfig.limit_total_torque`).
    """
    lines = [
        "<!-- Generated by `python -m core.character.mjcf` from core/character/skeleton.py;",
        "     do not edit by hand. DeepMimic's humanoid3d at 0.25 scale, +Z up, facing +x. -->",
        '<mujoco model="insactor_humanoid">',
        '  <compiler angle="radian" inertiafromgeom="true"/>',
        f'  <option timestep="{timestep:.9g}" gravity="0 0 -9.81" '
        f'iterations="{solver_iterations}"/>',
        "  <custom>",
        '    <numeric name="matrix_inv_iterations" data="0"/>',
        "  </custom>",
        "  <default>",
        f'    <geom contype="{BODY_CONTYPE}" conaffinity="{BODY_CONAFFINITY}" condim="3" '
        f'friction="1 0.005 0.0001" solref="{_fmt(contact_solref(timestep))}"/>',
        "  </default>",
        "  <worldbody>",
        f'    <geom name="floor" type="plane" size="40 40 0.1" contype="{FLOOR_CONTYPE}" '
        f'conaffinity="{FLOOR_CONAFFINITY}"/>',
        *_body_xml(skeleton, 0, 2),
        *(_projectile_xml() if projectile else []),
        "  </worldbody>",
        "  <actuator>",
        *_actuators_xml(skeleton, force_limited),
        "  </actuator>",
        "</mujoco>",
    ]
    return "\n".join(lines) + "\n"


def load_mujoco(xml: str | None = None):
    """A `mujoco.MjModel` of the humanoid (from the committed file unless `xml` is given)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(xml or HUMANOID_XML.read_text())


def load_brax(xml: str | None = None):
    """A Brax `System` of the humanoid (from the committed file unless `xml` is given)."""
    from brax.io import mjcf

    return mjcf.loads(xml or HUMANOID_XML.read_text())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if humanoid.xml is stale")
    args = parser.parse_args(argv)
    xml = mjcf_xml()
    if args.check:
        if HUMANOID_XML.read_text() != xml:
            print(f"{HUMANOID_XML} is stale: run python -m core.character.mjcf", file=sys.stderr)
            return 1
        return 0
    HUMANOID_XML.write_text(xml)
    print(f"wrote {HUMANOID_XML}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
