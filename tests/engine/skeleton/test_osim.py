"""Parsing OpenSim models: Rajagopal 2015 (3.x layout) facts and a hand-written OpenSim 4 model."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from intus.engine.errors import InputError, ModelError
from intus.engine.skeleton.data import rajagopal_osim_path
from intus.engine.skeleton.functions import LinearFunction, SimmSpline
from intus.engine.skeleton.kinematics import fk
from intus.engine.skeleton.osim import euler_xyz, load_osim


def test_rajagopal_counts_and_names(rajagopal):
    text = rajagopal_osim_path().read_text()
    # independent counts from the file text
    bodies = re.findall(r'<Body name="([^"]+)"', text)
    assert len(rajagopal.bodies) == len(bodies) - 1 == 22  # ground is not a body
    assert rajagopal.ground == "ground"
    assert len(rajagopal.joints) == 22
    types = [j.type for j in rajagopal.joints]
    assert types.count("CustomJoint") == 10 and types.count("PinJoint") == 10 and types.count("UniversalJoint") == 2
    assert len(rajagopal.coordinates) == len(re.findall(r"<Coordinate name=", text)) == 39
    assert len(rajagopal.independent_coordinates) == 37
    assert len(rajagopal.markers) == len(re.findall(r"<Marker name=", text))
    assert rajagopal.warnings == []
    # parent before child, every body has one joint
    seen = {"ground"}
    for j in rajagopal.joints:
        assert j.parent in seen
        seen.add(j.child)
    assert seen == {"ground", *rajagopal.body_names}


def test_rajagopal_coordinates_match_nimble(rajagopal):
    import nimblephysics as nimble

    osf = nimble.biomechanics.OpenSimParser.parseOsim(str(rajagopal_osim_path()))
    sk = osf.skeleton
    names = [d.getName() for d in sk.getDofs()]
    assert sorted(names) == sorted(rajagopal.independent_coordinates)
    lo, hi = sk.getPositionLowerLimits(), sk.getPositionUpperLimits()
    for i, n in enumerate(names):
        c = rajagopal.coordinate(n)
        if c.locked:  # nimble pins a locked coordinate at its default
            assert lo[i] == pytest.approx(c.default_value) and hi[i] == pytest.approx(c.default_value), n
        else:
            assert c.range == pytest.approx((lo[i], hi[i]), abs=1e-9), n
    assert sum(rajagopal.coordinate(n).locked for n in names) == 8  # subtalar, mtp, wrist flex / dev, r and l


def test_rajagopal_details(rajagopal):
    knee = rajagopal.coordinate("knee_angle_r")
    assert knee.range == pytest.approx((0.0, 2.0944)) and knee.motion_type == "rotational"
    assert rajagopal.coordinate("hip_flexion_r").range == pytest.approx((-0.52359878, 2.0943951))
    assert rajagopal.coordinate("pelvis_ty").default_value == pytest.approx(0.94)
    assert rajagopal.coordinate("pelvis_ty").motion_type == "translational"
    assert rajagopal.coordinate("subtalar_angle_r").locked and not rajagopal.coordinate("ankle_angle_r").locked
    assert rajagopal.coordinate("knee_angle_r_beta").motion_type == "coupled"
    (cc,) = [c for c in rajagopal.couplers if c.dependent == "knee_angle_r_beta"]
    assert cc.independent == ("knee_angle_r",) and isinstance(cc.function, LinearFunction)
    wk = rajagopal.joint("walker_knee_r")
    assert [a.name for a in wk.axes][:3] == ["rotation1", "rotation2", "rotation3"]
    assert isinstance(wk.axes[1].function, SimmSpline) and len(wk.axes[1].function.x) == 13
    assert np.allclose(wk.parent_offset[:3, 3], [-0.00809, -0.40796, -0.00275])
    assert np.allclose(wk.parent_offset[:3, :3], euler_xyz([-1.64156849, 1.4461808, 1.57079633]))
    assert np.allclose(wk.child_offset[:3, 3], [-0.00808954, -0.0035348, -0.00148474])
    racr = [m for m in rajagopal.markers if m.name == "RACR"][0]
    assert racr.body == "torso" and np.allclose(racr.location, [-0.003, 0.425, 0.13])
    assert rajagopal.body("femur_r").mass == pytest.approx(9.3014)
    assert rajagopal.body("pelvis").inertia[0, 0] == pytest.approx(0.1028)


def test_rajagopal_meshes_found(rajagopal):
    atts = [a for b in rajagopal.bodies for a in b.meshes]
    assert len(atts) == 81 and all(a.path is not None and a.path.is_file() for a in atts)
    assert {a.file for a in rajagopal.body("torso").meshes} == {"hat_spine.vtp", "hat_jaw.vtp", "hat_skull.vtp",
                                                                 "hat_ribs_scap.vtp"}
    hand = rajagopal.body("hand_r").meshes
    assert len(hand) == 27 and all(np.allclose(a.scale, 0.85) for a in hand)  # VisibleObject scale
    assert all(np.allclose(a.scale, 1.0) for a in rajagopal.body("femur_r").meshes)


# -- an OpenSim 4 model written by hand --------------------------------------------------
def _frame(name, parent, t, o):
    return (f'<PhysicalOffsetFrame name="{name}"><socket_parent>{parent}</socket_parent>'
            f'<translation>{" ".join(map(str, t))}</translation>'
            f'<orientation>{" ".join(map(str, o))}</orientation></PhysicalOffsetFrame>')


def _coord(name, lo=-1.0, hi=1.0, default=0.0):
    return (f'<Coordinate name="{name}"><default_value>{default}</default_value>'
            f'<range>{lo} {hi}</range><clamped>true</clamped><locked>false</locked></Coordinate>')


def _axis(name, coord, axis, func):
    return (f'<TransformAxis name="{name}"><coordinates>{coord}</coordinates>'
            f'<axis>{" ".join(map(str, axis))}</axis>{func}</TransformAxis>')


LIN = '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
ZERO = '<Constant name="function"><value>0</value></Constant>'
P_T = (0.1, 0.9, -0.05)
P_O = (0.0, 0.2, 0.0)
HIP_PARENT = ((0.02, -0.07, 0.08), (0.1, -0.2, 0.3))
HIP_CHILD = ((0.0, 0.01, 0.0), (0.0, 0.0, 0.15))
AX2 = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])  # non-orthogonal second axis
KNEE_PARENT = ((0.0, -0.4, 0.0), (0.05, 0.1, -0.2))
SPL_X = (0.0, 0.5, 1.0, 1.5, 2.0)
SPL_Y = (0.0, 0.01, 0.015, 0.012, 0.02)


def _toy_model(path: Path, ax2: tuple = tuple(AX2), with_geometry: bool = True,
               free_coords: tuple = ("rx", "ry", "rz", "tx", "ty", "tz")) -> None:
    body = ('<Body name="{n}"><mass>{m}</mass><mass_center>0 -0.1 0</mass_center>'
            '<inertia>0.1 0.2 0.3 0 0 0</inertia>{g}</Body>')
    geom = ('<attached_geometry><Mesh name="g"><socket_frame>..</socket_frame>'
            '<scale_factors>1 2 1</scale_factors><mesh_file>box.stl</mesh_file></Mesh></attached_geometry>')
    if not with_geometry:
        geom = ""
    comp = ('<components>' + _frame("thigh_geom_frame", "..", (0.0, -0.2, 0.0), (0.0, 0.0, 0.3))
            .replace("</PhysicalOffsetFrame>",
                     '<attached_geometry><Mesh name="g2"><socket_frame>..</socket_frame>'
                     '<mesh_file>box.stl</mesh_file></Mesh></attached_geometry></PhysicalOffsetFrame>')
            + '</components>')
    bodies = (body.format(n="pelvis", m=10, g=geom) + body.format(n="thigh", m=7, g=comp)
              + body.format(n="shank", m=3, g="") + body.format(n="foot", m=1, g="")
              + body.format(n="toe", m=0.1, g=""))
    free = ('<CustomJoint name="ground_pelvis"><socket_parent_frame>ground_offset</socket_parent_frame>'
            '<socket_child_frame>pelvis_offset</socket_child_frame><coordinates>'
            + "".join(_coord(n) for n in free_coords) + '</coordinates><frames>'
            + _frame("ground_offset", "/ground", P_T, P_O) + _frame("pelvis_offset", "/bodyset/pelvis", (0, 0, 0), (0, 0, 0))
            + '</frames><SpatialTransform>'
            + _axis("rotation1", "rz", (0, 0, 1), LIN) + _axis("rotation2", "rx", (1, 0, 0), LIN)
            + _axis("rotation3", "ry", (0, 1, 0), LIN) + _axis("translation1", "tx", (1, 0, 0), LIN)
            + _axis("translation2", "ty", (0, 1, 0), LIN) + _axis("translation3", "tz", (0, 0, 1), LIN)
            + '</SpatialTransform></CustomJoint>')
    mult = ('<MultiplierFunction name="function"><function><LinearFunction><coefficients>1 0</coefficients>'
            '</LinearFunction></function><scale>-0.5</scale></MultiplierFunction>')
    spl = (f'<SimmSpline name="function"><x>{" ".join(map(str, SPL_X))}</x>'
           f'<y>{" ".join(map(str, SPL_Y))}</y></SimmSpline>')
    hip = ('<CustomJoint name="hip"><socket_parent_frame>pelvis_offset</socket_parent_frame>'
           '<socket_child_frame>thigh_offset</socket_child_frame><coordinates>'
           + _coord("hip_a") + _coord("hip_b") + _coord("hip_c", 0.0, 2.0) + '</coordinates><frames>'
           + _frame("pelvis_offset", "/bodyset/pelvis", *HIP_PARENT) + _frame("thigh_offset", "/bodyset/thigh", *HIP_CHILD)
           + '</frames><SpatialTransform>'
           + _axis("rotation1", "hip_a", (1, 0, 0), LIN) + _axis("rotation2", "hip_b", ax2, LIN)
           + _axis("rotation3", "hip_c", (0, 1, 0), mult) + _axis("translation1", "hip_c", (1, 0, 0), spl)
           + _axis("translation2", "", (0, 1, 0), ZERO) + _axis("translation3", "", (0, 0, 1), ZERO)
           + '</SpatialTransform></CustomJoint>')
    knee = ('<PinJoint name="knee"><socket_parent_frame>thigh_offset</socket_parent_frame>'
            '<socket_child_frame>shank_offset</socket_child_frame><coordinates>' + _coord("knee", 0, 2)
            + '</coordinates><frames>' + _frame("thigh_offset", "/bodyset/thigh", *KNEE_PARENT)
            + _frame("shank_offset", "/bodyset/shank", (0, 0, 0), (0.05, 0.1, -0.2)) + '</frames></PinJoint>')
    ankle = ('<UniversalJoint name="ankle"><socket_parent_frame>shank_offset</socket_parent_frame>'
             '<socket_child_frame>foot_offset</socket_child_frame><coordinates>' + _coord("ank_x") + _coord("ank_y")
             + '</coordinates><frames>' + _frame("shank_offset", "/bodyset/shank", (0, -0.4, 0.01), (0, 0, 0.3))
             + _frame("foot_offset", "/bodyset/foot", (0.02, 0, 0), (0, 0, 0.3)) + '</frames></UniversalJoint>')
    weld = ('<WeldJoint name="mtp"><socket_parent_frame>foot_offset</socket_parent_frame>'
            '<socket_child_frame>toe_offset</socket_child_frame><frames>'
            + _frame("foot_offset", "/bodyset/foot", (0.15, -0.02, 0), (0, 0.4, 0))
            + _frame("toe_offset", "/bodyset/toe", (0, 0, 0), (0, 0, 0)) + '</frames></WeldJoint>')
    marker = ('<MarkerSet><objects><Marker name="M1"><socket_parent_frame>/bodyset/thigh</socket_parent_frame>'
              '<location>0.01 -0.2 0.03</location><fixed>false</fixed></Marker></objects></MarkerSet>')
    xml = ('<?xml version="1.0" encoding="UTF-8" ?><OpenSimDocument Version="40000"><Model name="toy">'
           '<Ground name="ground"/><BodySet name="bodyset"><objects>' + bodies + '</objects></BodySet>'
           '<JointSet name="jointset"><objects>' + free + hip + knee + ankle + weld + '</objects></JointSet>'
           + marker + '</Model></OpenSimDocument>')
    if not with_geometry:
        xml = xml.replace(comp, "")
    path.write_text(xml)
    geo = path.parent / "Geometry"
    geo.mkdir(exist_ok=True)
    (geo / "box.stl").write_text("solid b\nendsolid b\n")


def _T(rot: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def _off(t, o) -> np.ndarray:
    return _T(Rotation.from_euler("XYZ", o).as_matrix(), t)  # intrinsic X-Y-Z = body-fixed


def _rot(axis, angle) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def test_opensim4_model_frames_joints_geometry(tmp_path):
    path = tmp_path / "toy.osim"
    _toy_model(path)
    m = load_osim(path)
    assert m.body_names == ["pelvis", "thigh", "shank", "foot", "toe"]
    assert [j.type for j in m.joints] == ["CustomJoint", "CustomJoint", "PinJoint", "UniversalJoint", "WeldJoint"]
    assert m.independent_coordinates == ["rx", "ry", "rz", "tx", "ty", "tz", "hip_a", "hip_b", "hip_c", "knee",
                                         "ank_x", "ank_y"]
    assert m.version == 40000 and m.coordinate("hip_c").range == (0.0, 2.0)
    # geometry: on the body (scaled) and on a component offset frame of the thigh
    (g,) = m.body("pelvis").meshes
    assert g.path == tmp_path / "Geometry" / "box.stl" and np.allclose(g.scale, [1, 2, 1])
    (g2,) = m.body("thigh").meshes
    assert np.allclose(g2.offset, _off((0, -0.2, 0), (0, 0, 0.3)))
    (mk,) = m.markers
    assert mk.body == "thigh" and np.allclose(mk.location, [0.01, -0.2, 0.03])

    q = np.array([0.1, -0.2, 0.3, 0.05, -0.02, 0.01, 0.4, -0.3, 1.3, 0.9, 0.2, -0.35])
    res = fk(m, torch.tensor(q))
    rx, ry, rz, tx, ty, tz, a, b, c, kn, ax_, ay_ = q
    pel = _off(P_T, P_O) @ _T(_rot((0, 0, 1), rz) @ _rot((1, 0, 0), rx) @ _rot((0, 1, 0), ry), (tx, ty, tz))
    spl = SimmSpline(SPL_X, SPL_Y)(np.array([c]))[0]
    hip_fm = _T(_rot((1, 0, 0), a) @ _rot(AX2, b) @ _rot((0, 1, 0), -0.5 * c), (spl, 0, 0))
    thigh = pel @ _off(*HIP_PARENT) @ hip_fm @ np.linalg.inv(_off(*HIP_CHILD))
    shank = thigh @ _off(*KNEE_PARENT) @ _T(_rot((0, 0, 1), kn), (0, 0, 0)) @ np.linalg.inv(_off((0, 0, 0), (0.05, 0.1, -0.2)))
    foot = (shank @ _off((0, -0.4, 0.01), (0, 0, 0.3)) @ _T(_rot((1, 0, 0), ax_) @ _rot((0, 1, 0), ay_), (0, 0, 0))
            @ np.linalg.inv(_off((0.02, 0, 0), (0, 0, 0.3))))
    toe = foot @ _off((0.15, -0.02, 0), (0, 0.4, 0))
    for name, ref in zip(m.body_names, (pel, thigh, shank, foot, toe)):
        assert np.allclose(res.body(name)[0].numpy(), ref, atol=1e-12), name
    assert np.allclose(res.joint("hip")[0].numpy(), (pel @ _off(*HIP_PARENT) @ hip_fm)[:3, 3], atol=1e-12)


def test_opensim4_model_matches_nimble(tmp_path):
    """nimblephysics reads the same OpenSim 4 file; its joint positions and body frames agree
    with ours. Adapted to what nimble's joint conversion handles: orthogonal hip axes,
    coordinates declared in the order of the axes that use them, and no meshes (it crashes
    on the empty stand-in mesh file)."""
    import nimblephysics as nimble

    path = tmp_path / "toy.osim"
    _toy_model(path, ax2=(0, 0, 1), with_geometry=False, free_coords=("rz", "rx", "ry", "tx", "ty", "tz"))
    m = load_osim(path)
    osf = nimble.biomechanics.OpenSimParser.parseOsim(str(path))
    sk = osf.skeleton
    names = [d.getName() for d in sk.getDofs()]
    assert sorted(names) == sorted(m.independent_coordinates)
    rng = np.random.default_rng(1)
    joints = [sk.getJoint(i) for i in range(sk.getNumJoints())]
    for _ in range(5):
        q = rng.uniform(-0.8, 0.8, len(names))
        q[names.index("hip_c")] = rng.uniform(0.1, 1.9)
        for i, v in enumerate(q):  # nimble's array setters crash under numpy 2; set one by one
            sk.setPosition(i, float(v))
        ours = fk(m, torch.tensor([q[names.index(n)] for n in m.independent_coordinates]))
        theirs = sk.getJointWorldPositions(joints).reshape(-1, 3)
        for j, p in zip(joints, theirs):
            assert np.allclose(ours.joint(j.getName())[0].numpy(), p, atol=1e-9), j.getName()
        for b in m.body_names:
            ref = sk.getBodyNode(b).getWorldTransform().matrix()
            assert np.allclose(ours.body(b)[0].numpy(), ref, atol=1e-9), b


def test_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no such"):
        load_osim(tmp_path / "missing.osim")
    bad = tmp_path / "bad.osim"
    bad.write_text("<OpenSimDocument><Model")
    with pytest.raises(InputError, match="bad.osim"):
        load_osim(bad)
    path = tmp_path / "toy.osim"
    _toy_model(path)
    text = path.read_text()
    (tmp_path / "ell.osim").write_text(text.replace("PinJoint", "EllipsoidJoint"))
    with pytest.raises(ModelError, match="ell.osim.*EllipsoidJoint"):
        load_osim(tmp_path / "ell.osim")
    (tmp_path / "gcv.osim").write_text(text.replace("SimmSpline", "GCVSpline"))
    with pytest.raises(ModelError, match="GCVSpline"):
        load_osim(tmp_path / "gcv.osim")
    (tmp_path / "orphan.osim").write_text(text.replace("<socket_parent>/bodyset/shank</socket_parent>",
                                                       "<socket_parent>/bodyset/nowhere</socket_parent>", 1))
    with pytest.raises(ModelError, match="orphan.osim"):
        load_osim(tmp_path / "orphan.osim")
