"""The paper's objects as prismatic MuJoCo bodies, and the scene generator adding one to the hand.

Every object is a prism (axis along z) free in the hand's plane: slide x, slide y, hinge z.
Non-convex outlines (the crescent, the arbitrary shape) are unions of convex mesh prisms, because
MuJoCo collides convex hulls only. Dimensions are the paper's; mass, friction and contact softness
are stated per object in ``assets/README.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hapticpose.errors import HapticposeError

ASSET_DIR = Path(__file__).resolve().parent / "assets"
HAND_XML = ASSET_DIR / "hand.xml"
#: Prism height (out of the plane), metres: as tall as the pads so contact is on the mid-plane.
PRISM_HALF_HEIGHT_M = 0.015


class UnknownObjectError(HapticposeError, LookupError):
    """An object name that is not in the `OBJECTS` table."""


@dataclass(frozen=True)
class ObjectSpec:
    """One simulated object.

    Attributes:
        name: the dataset's name (``cyl30``, ``sqr``, ...).
        description: what it is, with its dimensions in mm.
        outline: list of convex polygons, each (K, 2) vertices in mm in the object frame; a
            single entry with ``circle_radius_mm`` set means a cylinder instead.
        circle_radius_mm: radius of a cylinder object, else ``None``.
        mass_kg: object mass.
        friction: sliding friction coefficient against the pads and links.
        solref: contact (timeconst s, damping ratio); a larger timeconst is a softer object.
        solimp: contact impedance (dmin, dmax, width m).
        theta_relative: the dataset reports θ relative to the first row (the cylinders).
        grasp_y_mm: nominal grasp position along the fingers, world y in mm.
        theta0_rad: nominal orientation at the grasp (absolute objects).
    """

    name: str
    description: str
    outline: tuple[np.ndarray, ...] = ()
    circle_radius_mm: float | None = None
    mass_kg: float = 0.03
    friction: float = 0.7
    solref: tuple[float, float] = (0.008, 1.0)
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    theta_relative: bool = False
    grasp_y_mm: float = 140.0
    theta0_rad: float = 0.0


def _ellipse(a_mm: float, b_mm: float, n: int = 32) -> np.ndarray:
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.column_stack([a_mm * np.cos(t), b_mm * np.sin(t)])


def _crescent_parts(r_out_mm: float, r_in_mm: float, offset_mm: float, parts: int) -> tuple:
    """Outer disc minus an offset inner disc, cut into ``parts`` convex quads along the arc.

    The inner disc's centre is ``offset_mm`` along +x; the horns point to +x (the table turns the
    crescent by 90° at the grasp, horns toward the fingertips, so both pads press its back).
    Each part spans the same angle on the outer and on the inner arc, so it is convex (its inner
    edge is a chord, which cuts at most the sagitta of the inner arc: under 1 mm for 10 parts).
    """
    x_int = (r_out_mm**2 - r_in_mm**2 + offset_mm**2) / (2.0 * offset_mm)
    y_int = np.sqrt(r_out_mm**2 - x_int**2)
    phi0 = np.arctan2(y_int, x_int)
    psi0 = np.arctan2(y_int, x_int - offset_mm)
    phis = np.linspace(phi0, 2.0 * np.pi - phi0, parts + 1)
    psis = np.linspace(psi0, 2.0 * np.pi - psi0, parts + 1)
    out = []
    for i in range(parts):
        po = [r_out_mm * np.array([np.cos(p), np.sin(p)])
              for p in np.linspace(phis[i], phis[i + 1], 4)]
        centre = np.array([offset_mm, 0.0])
        pi0 = centre + r_in_mm * np.array([np.cos(psis[i]), np.sin(psis[i])])
        pi1 = centre + r_in_mm * np.array([np.cos(psis[i + 1]), np.sin(psis[i + 1])])
        pts = np.array(po + [pi1, pi0])
        # Drop coincident tip points (the horns), which would make a degenerate hull.
        keep = [pts[0]]
        for p in pts[1:]:
            if min(np.linalg.norm(p - k) for k in keep) > 0.2:
                keep.append(p)
        out.append(np.array(keep))
    # Centre the outline on its area centroid so (x, y) is the object's centre.
    return tuple(out)


def _shift_to_centroid(parts: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    areas, cents = [], []
    for p in parts:
        x, y = p[:, 0], p[:, 1]
        xs, ys = np.roll(x, -1), np.roll(y, -1)
        cross = x * ys - xs * y
        a = cross.sum() / 2.0
        areas.append(abs(a))
        cents.append(np.array([((x + xs) * cross).sum(), ((y + ys) * cross).sum()]) / (6.0 * a))
    c = np.average(np.array(cents), axis=0, weights=np.array(areas))
    return tuple(p - c for p in parts)


#: The paper's objects (and the two extra cylinders of the issue), by dataset name.
OBJECTS: dict[str, ObjectSpec] = {
    spec.name: spec for spec in (
        ObjectSpec("cyl30", "cylinder, 30 mm diameter (the paper's main object)",
                   circle_radius_mm=15.0, mass_kg=0.035, theta_relative=True, grasp_y_mm=140.0),
        ObjectSpec("cyl20", "cylinder, 20 mm diameter", circle_radius_mm=10.0, mass_kg=0.016,
                   theta_relative=True, grasp_y_mm=140.0),
        ObjectSpec("cyl30_soft", "flexible cylinder, 30 mm diameter (soft contact, ~3 mm give)",
                   circle_radius_mm=15.0, mass_kg=0.03, solref=(0.012, 1.0),
                   solimp=(0.7, 0.95, 0.003), theta_relative=True, grasp_y_mm=140.0),
        ObjectSpec("cyl30_rough", "high-friction cylinder, 30 mm diameter (rubber sleeve, mu 1.4)",
                   circle_radius_mm=15.0, mass_kg=0.04, friction=1.4, theta_relative=True,
                   grasp_y_mm=140.0),
        ObjectSpec("sqr", "square prism 20 x 20 mm",
                   outline=(np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0],
                                      [-10.0, 10.0]]),),
                   mass_kg=0.02, grasp_y_mm=140.0),
        ObjectSpec("ellipse",
                   "elliptical prism, semi-axes r1 = 40 mm (along y at theta 0), r2 = 20 mm",
                   outline=(_ellipse(20.0, 40.0),), mass_kg=0.05, grasp_y_mm=135.0),
        ObjectSpec("crescent", "crescent prism, r_out = 50 mm, r_in = 40 mm (10 convex parts)",
                   outline=_shift_to_centroid(_crescent_parts(50.0, 40.0, 20.0, 10)),
                   mass_kg=0.04, grasp_y_mm=140.0, theta0_rad=float(np.pi / 2)),
        ObjectSpec("blob",
                   "arbitrary shape: an irregular pentagon with a 12 mm bump (2 convex parts)",
                   outline=_shift_to_centroid((
                       np.array([[-14.0, -12.0], [12.0, -15.0], [17.0, 6.0], [2.0, 16.0],
                                 [-15.0, 8.0]]),
                       np.array([[12.0, -8.0], [22.0, -4.0], [22.0, 6.0], [15.0, 4.0]]))),
                   mass_kg=0.025, grasp_y_mm=140.0),
    )
}


def object_spec(name: str) -> ObjectSpec:
    """The `ObjectSpec` of ``name``.

    Raises:
        UnknownObjectError: not in `OBJECTS` (the message lists the known names).
    """
    try:
        return OBJECTS[name]
    except KeyError:
        raise UnknownObjectError(
            f"unknown sim object {name!r}; known: {', '.join(OBJECTS)}") from None


def _fmt(values: np.ndarray | tuple | list) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def object_xml(spec: ObjectSpec) -> tuple[str, str]:
    """MJCF fragments ``(assets, body)`` for ``spec`` (the body is placed at the origin)."""
    # The mass comes from a density (spec.mass_kg over the prism's volume) so that the compiler
    # derives everything that depends on it (inertia, subtree mass, the constraint solver's
    # inverse weights) from the right mass; scaling body_mass after compiling leaves those stale.
    density = spec.mass_kg / _prism_volume_m3(spec)
    contact = (f'density="{density:.12g}" contype="2" conaffinity="1" condim="3" '
               f'friction="{spec.friction:g} 0.005 0.0001" '
               f'solref="{_fmt(spec.solref)}" solimp="{_fmt(spec.solimp)}"')
    assets, geoms = [], []
    h = PRISM_HALF_HEIGHT_M
    if spec.circle_radius_mm is not None:
        r = spec.circle_radius_mm / 1000.0
        geoms.append(f'<geom name="object_0" type="cylinder" size="{r:g} {h:g}" {contact} '
                     f'rgba="0.2 0.5 0.8 1"/>')
    else:
        for i, poly in enumerate(spec.outline):
            xy = np.asarray(poly, dtype=np.float64) / 1000.0
            verts = np.concatenate([np.column_stack([xy, np.full(len(xy), z)]) for z in (-h, h)])
            assets.append(f'<mesh name="object_part{i}" vertex="{_fmt(verts)}"/>')
            geoms.append(f'<geom name="object_{i}" type="mesh" mesh="object_part{i}" {contact} '
                         f'rgba="0.2 0.5 0.8 1"/>')
    body = ('<body name="object" pos="0 0 0">\n'
            '  <joint name="object_x" type="slide" axis="1 0 0" damping="0.02"/>\n'
            '  <joint name="object_y" type="slide" axis="0 1 0" damping="0.02"/>\n'
            '  <joint name="object_theta" type="hinge" axis="0 0 1" damping="2e-5"/>\n'
            + "".join(f"  {g}\n" for g in geoms) +
            '  <site name="object_centre" size="0.002"/>\n'
            '</body>')
    return "\n".join(assets), body


def scene_xml(spec: ObjectSpec) -> str:
    """The full MJCF of the hand with ``spec``'s object (hand.xml with the object inserted)."""
    text = HAND_XML.read_text()
    assets, body = object_xml(spec)
    for marker in ("<!-- scene:assets -->", "<!-- scene:object -->"):
        if marker not in text:
            raise HapticposeError(f"{HAND_XML}: scene marker {marker!r} is missing")
    text = text.replace("<!-- scene:assets -->", assets).replace("<!-- scene:object -->", body)
    return text.replace('model="hapticpose_hand"', f'model="hapticpose_hand_{spec.name}"')


def _prism_volume_m3(spec: ObjectSpec) -> float:
    """Volume of the object's prism (sum of its convex parts), m³."""
    h = 2.0 * PRISM_HALF_HEIGHT_M
    if spec.circle_radius_mm is not None:
        return float(np.pi * (spec.circle_radius_mm / 1000.0) ** 2 * h)
    area = 0.0
    for poly in spec.outline:
        xy = np.asarray(poly, dtype=np.float64) / 1000.0
        area += 0.5 * abs(float(np.sum(xy[:, 0] * np.roll(xy[:, 1], -1)
                                       - np.roll(xy[:, 0], -1) * xy[:, 1])))
    return area * h


#: File name of the checked-in stand-alone scene (the default object, cyl30).
SCENE_FILE = "scene.xml"


def scene_file_xml(spec: ObjectSpec, hand_file: str = "hand.xml") -> str:
    """A stand-alone MJCF scene for ``spec``: includes the hand file and adds the object.

    Unlike `scene_xml` (what `SimHand` loads), the result stands on its own in a viewer
    (``python -m mujoco.viewer --mjcf scene.xml``); a keyframe ``grasp`` puts the object at its
    nominal grasp position with the fingers at the taut open posture. The compiled model is the
    same as `scene_xml`'s.

    Args:
        spec: the object.
        hand_file: path of ``hand.xml`` as the scene file will see it (relative to the scene's
            folder, or absolute).

    Returns:
        The MJCF text (`assets/scene.xml` is this for cyl30).
    """
    import mujoco

    assets, body = object_xml(spec)
    # The keyframe needs every qpos in the model's order: read it off the compiled scene.
    model = mujoco.MjModel.from_xml_string(scene_xml(spec))
    qpos = model.qpos0.copy()
    for i in (1, 2):
        tid = model.tendon(f"f{i}_tendon").id
        prox = model.joint(f"f{i}_proximal")
        adr, num = model.tendon_adr[tid], model.tendon_num[tid]
        coef = {int(model.wrap_objid[k]): float(model.wrap_prm[k]) for k in range(adr, adr + num)}
        qpos[prox.qposadr[0]] = model.tendon_range[tid, 1] / coef[prox.id]
    qpos[model.joint("object_y").qposadr[0]] = spec.grasp_y_mm / 1000.0
    qpos[model.joint("object_theta").qposadr[0]] = spec.theta0_rad
    indent = "\n".join(f"    {line}" for line in body.splitlines())
    return (f"<!-- Stand-alone scene: the hand of {hand_file} holding {spec.name} "
            f"({spec.description}).\n"
            f"     Generated by hapticpose.drivers.sim.objects.scene_file_xml; SimHand builds "
            f"the same model\n     from scene_xml(). View: python -m mujoco.viewer --mjcf "
            f"THIS_FILE -->\n"
            f'<mujoco model="hapticpose_hand_{spec.name}_scene">\n'
            f'  <include file="{hand_file}"/>\n'
            + (f"  <asset>\n    {assets}\n  </asset>\n" if assets else "")
            + f"  <worldbody>\n{indent}\n  </worldbody>\n"
            f'  <keyframe>\n    <key name="grasp" qpos="{_fmt(qpos)}"/>\n  </keyframe>\n'
            "</mujoco>\n")


def set_object_mass(model, spec: ObjectSpec) -> None:  # noqa: ANN001
    """Set the object body's mass to ``spec.mass_kg`` in a compiled MuJoCo model, in place.

    Scales mass and inertia, then recomputes the constants derived from them (subtree masses,
    inverse weights) with ``mj_setConst``. `scene_xml` already compiles the right mass (from a
    density), so `SimHand` does not need this; it is for models built otherwise.
    """
    import mujoco

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    scale = spec.mass_kg / float(model.body_mass[bid])
    model.body_mass[bid] *= scale
    model.body_inertia[bid] *= scale
    mujoco.mj_setConst(model, mujoco.MjData(model))
