"""MuJoCo scenes of thesis 5.1: peg physics, grasping, determinism, layouts, bad input.

Reference values are geometric closed forms: a peg of diameter d tilted by theta in a hole of
diameter D wedges at insertion depth L = (D - d cos theta) / sin theta (two-point contact);
(below the straight wall's top edge, one mouth bevel down); a lateral offset within the
bevel is funnelled in, one larger than clearance + bevel puts the peg's bottom face on the rim.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from teleonudge.models import geometry as G
from teleonudge.models import robot as R
from teleonudge.models.config import ParameterError
from teleonudge.models.tasks import GearboxTask, InsertionTask, Layout
from teleonudge.plant import scenes as S

JOINT_STIFFNESS = np.array([800.0, 800.0, 800.0, 800.0, 200.0, 200.0, 100.0])  # [N m/rad]


# ------------------------------------------------------------------------------ helpers


def _drive_arm(scene: S.Scene, q_ref, gripper: float, steps: int, record=None) -> None:
    """Scripted joint PD with bias compensation (plant/scenes.joint_pd_torque)."""
    m, d = scene.model, scene.data
    limits = np.array(scene.robot.torque_limits)
    scene.set_gripper(gripper)
    for _ in range(steps):
        target = q_ref(d.time) if callable(q_ref) else q_ref
        tau = S.joint_pd_torque(scene.arm_q(), scene.arm_qd(), target, scene.arm_bias(), JOINT_STIFFNESS, 1.0, scene.arm_mass_diag(), limits)
        scene.set_arm_torque(tau)
        mujoco.mj_step(m, d)
        if record is not None:
            record()


def _smooth(q0: np.ndarray, q1: np.ndarray, t0: float, duration: float):
    def f(t: float) -> np.ndarray:
        s = float(np.clip((t - t0) / duration, 0.0, 1.0))
        return q0 + (q1 - q0) * s * s * (3.0 - 2.0 * s)

    return f


def _lift_and_measure(scene: S.Scene, part: str, q_grasp: np.ndarray, lift: float = 0.10, duration: float = 2.0) -> tuple[float, float, float, int]:
    """Lift the TCP by ``lift`` over ``duration`` with the gripper squeezing; return
    (part rise [m], worst relative displacement part/TCP [m], worst relative rotation [rad],
    fingers touching at the end)."""
    arm = R.make_arm("pinocchio", scene.robot)
    top = R.solve_top_down_ik(arm, scene.ee_pose()[:3, 3] + [0, 0, lift], q_grasp, q_posture=q_grasp)
    assert top.converged
    rel0 = G.compose(G.transform_inverse(scene.ee_pose()), scene.part_pose(part))
    z0 = scene.part_pose(part)[2, 3]
    worst = [0.0, 0.0]

    def record() -> None:
        rel = G.compose(G.transform_inverse(scene.ee_pose()), scene.part_pose(part))
        worst[0] = max(worst[0], float(np.linalg.norm(rel[:3, 3] - rel0[:3, 3])))
        worst[1] = max(worst[1], G.rotation_angle(rel[:3, :3] @ rel0[:3, :3].T))

    steps = int(round(duration / scene.model.opt.timestep))
    _drive_arm(scene, _smooth(q_grasp, top.q, scene.time, duration), 0.0, steps, record)
    return scene.part_pose(part)[2, 3] - z0, worst[0], worst[1], scene.finger_contacts(part)


def _insert_with_driver(task: InsertionTask, peg: str, offset: float, tilt_deg: float, speed: float = 0.02,
                        options: S.SceneOptions | None = None) -> list[tuple[float, float, float]]:
    """Drive the peg straight down the hole axis; return (driver travel below the mouth [mm],
    peg depth below the mouth [mm], contact normal force on the peg [N]) samples."""
    scene = S.build_insertion_scene(task, peg=peg, with_robot=False, peg_driver=True, driver_tilt=math.radians(tilt_deg), options=options)
    m, d = scene.model, scene.data
    mouth = task.hole_axis_pose(peg)[:3, 3]
    # place the (free, not yet touching) driver 3 mm above the hole mouth, offset in x
    start = mouth + [offset, 0.0, 0.003]
    d.mocap_pos[0] = start
    mujoco.mj_forward(m, d)
    ax = [m.actuator(f"{S.PEG_DRIVER}_{a}").id for a in "xyz"]
    travel = 0.003 + task.receptacle.hole_depth + 0.001  # to full depth, 1 mm past the bottom
    steps = int(round((travel / speed + 0.2) / m.opt.timestep))
    samples = []
    for i in range(steps):
        d.ctrl[ax[2]] = -min(speed * d.time, travel)
        mujoco.mj_step(m, d)
        if i % 50 == 0 or i == steps - 1:
            depth = mouth[2] - scene.part_pose(peg)[2, 3]
            samples.append(((-d.ctrl[ax[2]] - 0.003) * 1e3, depth * 1e3, scene.contact_force(peg)))
    return samples


def _print_profile(label: str, samples: list[tuple[float, float, float]]) -> None:
    print(f"\n{label}: driver depth [mm] / peg depth [mm] / contact force [N]")
    for s in samples[:: max(1, len(samples) // 12)] + [samples[-1]]:
        print(f"   {s[0]:7.2f}  {s[1]:7.2f}  {s[2]:9.2f}")


# ------------------------------------------------------------------------- peg physics


def _check_peg_physics(task: InsertionTask, peg: str) -> None:
    p = task.peg(peg)
    D = 2 * task.hole_radius(peg)
    depth = task.receptacle.hole_depth * 1e3
    c = task.peg_clearance(peg)

    aligned = _insert_with_driver(task, peg, 0.0, 0.0)
    _print_profile(f"{peg} aligned", aligned)
    assert aligned[-1][1] >= depth - 0.2, "aligned peg must reach full depth (within 0.2 mm: contact softness)"
    free = [s[2] for s in aligned if s[0] < depth - 1.0]
    assert max(free) < 1.0, "an aligned peg slides in without touching the walls"

    within = _insert_with_driver(task, peg, 0.8 * c, 0.0)
    assert within[-1][1] >= depth - 0.2, "a lateral offset inside the clearance still enters"

    bevel = task.receptacle.chamfer
    if bevel > 0.0:  # an offset the 45-degree mouth bevel funnels: the peg slides down the cone and enters
        funnel = _insert_with_driver(task, peg, c + 0.7 * bevel, 0.0)
        _print_profile(f"{peg} lateral offset {(c + 0.7 * bevel) * 1e3:.2f} mm (inside the {bevel * 1e3:.1f} mm bevel)", funnel)
        assert funnel[-1][1] >= depth - 0.2, "an offset inside the mouth's bevel is funnelled in"
    off = 2.0 * c + bevel  # beyond clearance and bevel: the bottom face lands on the flat top
    offset = _insert_with_driver(task, peg, off, 0.0)
    _print_profile(f"{peg} lateral offset {off * 1e3:.1f} mm (> clearance {c * 1e3:.1f} mm + bevel {bevel * 1e3:.1f} mm)", offset)
    assert offset[-1][1] < 0.5, "an offset peg stays on the rim"
    forces = [s[2] for s in offset if s[0] > 5.0]
    assert forces[-1] > 5 * forces[0] > 0.0, "the contact force rises as the driver pushes on"

    tilted = _insert_with_driver(task, peg, 0.0, 2.0)
    _print_profile(f"{peg} tilted 2 deg", tilted)
    th = math.radians(2.0)
    # two-point wedging depth [mm] below the straight wall's top edge, which lies one bevel below the mouth
    wedge = ((D - p.diameter * math.cos(th)) / math.sin(th) + bevel) * 1e3
    print(f"   closed-form wedging depth {wedge:.2f} mm of {depth:.0f} mm")
    final_depth = tilted[-1][1]
    assert final_depth < depth - 5.0, "a tilted peg jams before full depth"
    assert final_depth == pytest.approx(wedge, abs=1.5)  # 1.5 mm: contact softness + polygon
    jam_forces = [s[2] for s in tilted if s[0] > final_depth + 2.0]  # the driver 2 mm past the jam and on
    assert jam_forces[-1] > 1.5 * jam_forces[0] and jam_forces[-1] > 50.0, "force rises once jammed"


def test_peg_enters_when_aligned_and_jams_when_tilted_or_offset() -> None:
    task = InsertionTask.from_config()
    _check_peg_physics(task, "peg_medium")


@pytest.mark.slow
@pytest.mark.parametrize("peg", ["peg_small", "peg_large"])
def test_peg_physics_for_the_other_pegs(peg: str) -> None:
    _check_peg_physics(InsertionTask.from_config(), peg)


# ----------------------------------------------------------------------------- grasping

# Tolerances of "holds without slipping": the part may shift against the pads by contact
# compliance under the lift's acceleration (soft-contact penetration ~0.5 mm per pad), not by
# sliding; 3 mm / 3 deg over the 2 s lift would be a visible slip.
SLIP_TOL_M, SLIP_TOL_RAD = 0.003, math.radians(3.0)


def _grasp_gearbox_part(scene: S.Scene, part: str) -> None:
    task: GearboxTask = scene.task
    arm = R.make_arm("pinocchio", scene.robot)
    home = S.home_configuration(scene.robot)
    ik = R.solve_top_down_ik(arm, task.pick_position(part, scene.layout), home, q_posture=home)
    assert ik.converged
    scene.reset()
    d = scene.data
    d.qpos[scene.arm_qadr] = ik.q  # start at the grasp pose with open fingers
    d.qpos[scene.finger_qadr] = scene.robot.gripper.max_width / 2
    mujoco.mj_forward(scene.model, d)
    _drive_arm(scene, ik.q, scene.robot.gripper.max_width, 100)
    _drive_arm(scene, ik.q, 0.0, 500)  # close: ~0.12 m/s per finger, then squeeze
    assert scene.finger_contacts(part) == 2
    rise, slip, rot, fingers = _lift_and_measure(scene, part, scene.arm_q())
    print(f"\n{part}: lifted {rise * 1e3:.1f} mm, worst shift {slip * 1e3:.2f} mm, {math.degrees(rot):.2f} deg, width {scene.gripper_width() * 1e3:.1f} mm")
    assert rise > 0.095
    assert slip < SLIP_TOL_M and rot < SLIP_TOL_RAD
    assert fingers == 2


@pytest.fixture(scope="module")
def gearbox_scene() -> S.Scene:
    return S.build_gearbox_scene()


@pytest.mark.parametrize("part", ["gear_large", "shaft_small"])
def test_gripper_grasps_and_lifts_gearbox_parts(gearbox_scene: S.Scene, part: str) -> None:
    _grasp_gearbox_part(gearbox_scene, part)


@pytest.mark.slow
@pytest.mark.parametrize("part", ["shaft_large", "gear_medium", "gear_small"])
def test_gripper_grasps_and_lifts_remaining_gearbox_parts(gearbox_scene: S.Scene, part: str) -> None:
    _grasp_gearbox_part(gearbox_scene, part)


def _lift_grasped_peg(peg: str) -> None:
    scene = S.build_insertion_scene(peg=peg)
    q0 = scene.arm_q()
    _drive_arm(scene, q0, 0.0, 300)  # the peg starts in the gripper: settle the squeeze
    assert scene.finger_contacts(peg) == 2
    rise, slip, rot, fingers = _lift_and_measure(scene, peg, q0)
    print(f"\n{peg}: lifted {rise * 1e3:.1f} mm, worst shift {slip * 1e3:.2f} mm, {math.degrees(rot):.2f} deg")
    assert rise > 0.095 and slip < SLIP_TOL_M and rot < SLIP_TOL_RAD and fingers == 2


def test_grasped_peg_is_held_while_lifting() -> None:
    _lift_grasped_peg("peg_medium")


@pytest.mark.slow
@pytest.mark.parametrize("peg", ["peg_small", "peg_large"])
def test_other_grasped_pegs_are_held_while_lifting(peg: str) -> None:
    _lift_grasped_peg(peg)


def test_insertion_scene_starts_with_the_peg_between_the_fingers() -> None:
    task = InsertionTask.from_config()
    scene = S.build_insertion_scene(task)
    peg = task.active_peg
    T_tcp = task.start_tcp_pose(peg)
    np.testing.assert_allclose(scene.ee_pose()[:3, 3], T_tcp[:3, 3], atol=1e-4)
    np.testing.assert_allclose(scene.part_pose(peg)[:3, 3], T_tcp[:3, 3] - [0, 0, task.grasp_height(peg)], atol=1e-9)
    assert scene.gripper_width() == pytest.approx(task.peg(peg).diameter, abs=1e-9)


# -------------------------------------------------------------------------- determinism


def _trajectory(seed: int) -> tuple[str, np.ndarray]:
    scene = S.build_gearbox_scene(rng=np.random.default_rng(seed))
    q0 = scene.arm_q()
    q1 = q0 + np.array([0.2, -0.15, 0.1, 0.2, -0.2, 0.15, 0.3])
    out = []
    _drive_arm(scene, _smooth(q0, q1, 0.0, 1.5), 0.0, 2000, record=lambda: out.append(scene.data.qpos.copy()))
    return scene.spec.to_xml(), np.array(out)


def test_same_seed_same_scene_and_same_two_second_trajectory() -> None:
    xml_a, traj_a = _trajectory(7)
    xml_b, traj_b = _trajectory(7)
    assert xml_a == xml_b
    assert traj_a.shape == (2000, traj_a.shape[1])
    assert np.array_equal(traj_a, traj_b), "bit-for-bit identical qpos over 2 s"
    xml_c, _ = S.build_gearbox_scene(rng=np.random.default_rng(8)).spec.to_xml(), None
    assert xml_c != xml_a


# ------------------------------------------------------------------------------ layouts


def _assert_layout_ok(task: GearboxTask, layout: Layout, robot: R.RobotConfig) -> None:
    names = task.parts
    plate = task.base_plate
    for n in names:
        assert robot.active_mount.in_workspace(task.pick_position(n, layout))
        # outside the base plate's footprint
        local = G.transform_point(G.transform_inverse(plate.T_W_plate), [*layout.xy(n), 0.0])
        r = task.footprint_radius(n)
        assert abs(local[0]) > plate.size[0] / 2 + r or abs(local[1]) > plate.size[1] / 2 + r
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.linalg.norm(layout.xy(a) - layout.xy(b)) >= task.footprint_radius(a) + task.footprint_radius(b)


def test_random_layouts_are_reachable_and_non_overlapping() -> None:
    task = GearboxTask.from_config()
    robot = R.RobotConfig.default()
    layouts = [S.sample_gearbox_layout(task, np.random.default_rng(s), robot) for s in range(25)]
    for lay in layouts:
        _assert_layout_ok(task, lay, robot)
    assert len({tuple(lay.placements["gear_large"]) for lay in layouts}) == 25
    assert S.sample_gearbox_layout(task, np.random.default_rng(3), robot) == S.sample_gearbox_layout(task, np.random.default_rng(3), robot)


def test_training_scene_cubes_start_outside_the_target_area() -> None:
    scene = S.build_training_scene(rng=np.random.default_rng(1))
    task = scene.task
    for c in task.cubes:
        T = scene.part_pose(c.name)
        assert not task.target_area.contains(T[:2, 3])
        assert scene.model.body(c.name).mass[0] == pytest.approx(c.mass)


# ---------------------------------------------------------------------------- structure


def test_hole_rings_leave_exactly_the_configured_clearance() -> None:
    """Every ring segment's inner face lies at the hole radius from the axis (the polygon's
    apothem), so the smallest gap around a centred peg is the configured clearance."""
    task = InsertionTask.from_config()
    scene = S.build_insertion_scene(task, with_robot=False, peg_driver=True)
    m, d = scene.model, scene.data
    for i, p in enumerate(task.pegs):
        axis = task.hole_axis_pose(p.name)[:3, 3]
        for k in range(S.SceneOptions().receptacle_segments):
            gid = m.geom(f"receptacle_hole{i}_seg{k}").id
            centre = d.geom_xpos[gid]
            normal = d.geom_xmat[gid].reshape(3, 3)[:, 0]  # the box's radial axis
            inner = float(np.dot(centre[:2] - axis[:2], normal[:2])) - m.geom_size[gid][0]
            assert inner == pytest.approx(task.hole_radius(p.name), abs=1e-12)


def test_receptacle_holes_are_octagons_with_the_stated_corner_gap() -> None:
    """The receptacle's wall rings have ``receptacle_segments`` boxes; two neighbouring inner faces
    meet at (hole radius) / cos(pi / n) from the axis (the opening's largest gap, documented
    in plant/scenes.py), and segment k faces 2 pi k / n in the receptacle frame."""
    task = InsertionTask.from_config()
    n = S.SceneOptions().receptacle_segments
    scene = S.build_insertion_scene(task, with_robot=False, peg_driver=True)
    m, d = scene.model, scene.data
    for i, p in enumerate(task.pegs):
        axis = task.hole_axis_pose(p.name)[:3, 3]
        names = [m.geom(g).name for g in range(m.ngeom)]
        assert sum(nm.startswith(f"receptacle_hole{i}_seg") for nm in names) == n
        lines = []
        for k in range(n):
            gid = m.geom(f"receptacle_hole{i}_seg{k}").id
            normal = d.geom_xmat[gid].reshape(3, 3)[:2, 0]
            assert math.atan2(normal[1], normal[0]) % (2 * math.pi) == pytest.approx(2 * math.pi * k / n % (2 * math.pi), abs=1e-12)
            # the inner face's distance from the hole axis, measured from the box (centre, half-size)
            inner = float(np.dot(d.geom_xpos[gid][:2] - axis[:2], normal)) - m.geom_size[gid][0]
            assert inner == pytest.approx(task.hole_radius(p.name), abs=1e-12)
            lines.append((normal, inner))
        (n0, a0), (n1, a1) = lines[0], lines[1]
        corner = np.linalg.solve(np.array([n0, n1]), [a0, a1])  # where faces 0 and 1 meet (axis frame)
        assert np.linalg.norm(corner) == pytest.approx(task.hole_radius(p.name) / math.cos(math.pi / n), abs=1e-12)


def test_insertion_pegs_collide_as_their_cylinder_below_a_rounded_top() -> None:
    """Capsule shaft + foot (plant/scenes.py): points on the peg cylinder's surface up to
    ``length - radius`` lie on the union's surface (inside or on one geom, and 1 um outward
    outside both); the top is the capsule's hemisphere; the visual cylinder does not collide."""
    task = InsertionTask.from_config()
    scene = S.build_insertion_scene(task)
    m = scene.model

    def local(gid: int, p: np.ndarray) -> np.ndarray:
        return p - m.geom_pos[gid]  # the peg's geoms are axis-aligned in the body frame

    def inside(gid: int, p: np.ndarray) -> float:  # signed distance, < 0 inside
        q = local(gid, p)
        r, h = m.geom_size[gid][0], m.geom_size[gid][1]
        if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = np.clip(q[2], -h, h)
            return float(np.linalg.norm(q - [0.0, 0.0, z]) - r)
        dr, dz = math.hypot(q[0], q[1]) - r, abs(q[2]) - h
        return float(min(max(dr, dz), 0.0) + math.hypot(max(dr, 0.0), max(dz, 0.0)))

    rng = np.random.default_rng(0)
    for p in task.pegs:
        r, L = p.diameter / 2, p.length
        shaft, foot, visual = (m.geom(f"{p.name}_{s}").id for s in ("geom", "foot", "visual"))
        assert m.geom_type[shaft] == mujoco.mjtGeom.mjGEOM_CAPSULE and m.geom_type[foot] == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert m.geom_contype[visual] == 0 and m.geom_conaffinity[visual] == 0
        for _ in range(400):
            a, z = rng.uniform(0, 2 * math.pi), rng.uniform(0.0, L - r)
            side = np.array([r * math.cos(a), r * math.sin(a), z])
            rho = rng.uniform(0.0, r)
            bottom = np.array([rho * math.cos(a), rho * math.sin(a), 0.0])
            for pt, out in ((side, np.array([math.cos(a), math.sin(a), 0.0])), (bottom, np.array([0.0, 0.0, -1.0]))):
                assert min(inside(shaft, pt), inside(foot, pt)) <= 1e-12
                assert min(inside(shaft, pt + 1e-6 * out), inside(foot, pt + 1e-6 * out)) > 0.0
        assert inside(shaft, np.array([0.0, 0.0, L])) == pytest.approx(0.0, abs=1e-12)  # the dome's apex is the top centre


def _collide(m, g1: int, g2: int) -> bool:
    """MuJoCo's bitmask rule: (contype1 & conaffinity2) or (contype2 & conaffinity1)."""
    return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))


def test_rim_boxes_meet_feet_and_robot_but_not_peg_shafts() -> None:
    """The receptacle's mouth and bevel boxes collide with every peg's foot and the finger
    pads, not with the capsule shafts; walls, bottom and fill collide with both; the gearbox's
    seat bevels still meet its (cylindrical) shafts."""
    scene = S.build_insertion_scene()
    m = scene.model
    names = [m.geom(g).name for g in range(m.ngeom)]
    rim = [g for g, n in enumerate(names) if n.startswith("receptacle_hole") and ("_mouth_" in n or "_chamfer_" in n)]
    rest = [g for g, n in enumerate(names) if n.startswith("receptacle_") and g not in rim]
    assert len(rim) == 3 * 2 * S.SceneOptions().receptacle_rim_segments and rest
    pad = m.geom("panda_leftfinger_collision3").id
    for p in scene.task.pegs:
        shaft, foot = m.geom(f"{p.name}_geom").id, m.geom(f"{p.name}_foot").id
        assert not any(_collide(m, shaft, g) for g in rim)
        assert all(_collide(m, foot, g) and _collide(m, pad, g) for g in rim)
        assert all(_collide(m, shaft, g) and _collide(m, foot, g) for g in rest)
        assert _collide(m, shaft, pad) and _collide(m, foot, pad) and _collide(m, foot, m.geom("table_top").id)
    gb = S.build_gearbox_scene().model
    seat_bevels = [g for g in range(gb.ngeom) if "_chamfer_" in gb.geom(g).name or "_mouth_" in gb.geom(g).name]
    assert seat_bevels and all(_collide(gb, gb.geom("shaft_large_geom").id, g) for g in seat_bevels)


@pytest.mark.parametrize("tilt_deg", [20.0, 40.0, 60.0])
def test_steeply_tilted_peg_stops_where_the_plain_cylinder_does(tilt_deg: float) -> None:
    """A peg leaning 20 / 40 degrees, driven down onto the bevel, stops where the plain cylinder
    (peg_collision = "cylinder": one geom, no rim bits) stops: within 0.4 mm (contact softness;
    measured <= 0.3 mm). At 60 degrees, beyond the 45 degrees up to which the shaft's rim
    exclusion is exact (plant/scenes.py), the shaft's side may pass the far bevel onto the wall
    top: at most the bevel (1.5 mm) lower (measured 0.7 mm)."""
    task = InsertionTask.from_config()
    c, bevel = task.peg_clearance("peg_medium"), task.receptacle.chamfer
    for offset in (0.0, c + 0.7 * bevel):
        composite = _insert_with_driver(task, "peg_medium", offset, tilt_deg)
        cylinder = _insert_with_driver(task, "peg_medium", offset, tilt_deg, options=S.SceneOptions(peg_collision="cylinder"))
        assert composite[-1][1] < 5.0  # jammed at the mouth, not inserted
        if tilt_deg < 45.0:
            assert composite[-1][1] == pytest.approx(cylinder[-1][1], abs=0.4)
        else:
            assert 0.0 <= composite[-1][1] - cylinder[-1][1] <= bevel * 1e3


def _pull_out_from_corner(task: InsertionTask, peg: str, push: float, options: S.SceneOptions | None = None,
                          depth: float = 0.02, speed: float = 0.02) -> tuple[float, float, float]:
    """Drive the peg ``depth`` into its hole, press it sideways towards an octagon corner (the
    driver commanded ``push`` [m] off-axis at 22.5 degrees in the receptacle frame), then pull it
    straight up at ``speed`` [m/s] to 10 mm above the mouth, still pressing. Returns (peg axis
    off-axis [m] while pressed, peak pull: driver spring stretch x stiffness [N], end depth below
    the mouth [m]; < 0: out)."""
    scene = S.build_insertion_scene(task, peg=peg, with_robot=False, peg_driver=True, options=options)
    m, d = scene.model, scene.data
    mouth = task.hole_axis_pose(peg)[:3, 3]
    d.mocap_pos[0] = mouth + [0.0, 0.0, 0.003]
    mujoco.mj_forward(m, d)
    ax = [m.actuator(f"{S.PEG_DRIVER}_{a}").id for a in "xyz"]
    jz = m.jnt_qposadr[m.joint(f"{S.PEG_DRIVER}_z").id]
    a = math.radians(22.5) + task.receptacle.yaw
    dt = m.opt.timestep
    down = 0.003 + depth
    for i in range(int(round((down / speed + 0.2) / dt))):
        d.ctrl[ax[2]] = -min(speed * i * dt, down)
        mujoco.mj_step(m, d)
    for i in range(int(round(0.3 / dt))):  # press sideways, ramped over 0.1 s
        f = min(1.0, i * dt / 0.1)
        d.ctrl[ax[0]], d.ctrl[ax[1]] = f * push * math.cos(a), f * push * math.sin(a)
        mujoco.mj_step(m, d)
    p = scene.part_pose(peg)[:3, 3]
    off = math.hypot(p[0] - mouth[0], p[1] - mouth[1])
    z0, up, stretch = d.ctrl[ax[2]], depth + 0.01, 0.0
    for i in range(int(round((up / speed + 0.3) / dt))):
        d.ctrl[ax[2]] = z0 + min(speed * i * dt, up)
        mujoco.mj_step(m, d)
        stretch = max(stretch, d.ctrl[ax[2]] - d.qpos[jz])
    opts = options or S.SceneOptions()
    return off, opts.driver_stiffness * stretch, mouth[2] - scene.part_pose(peg)[2, 3]


def test_peg_pulled_out_while_pressed_into_an_octagon_corner_comes_out_as_from_the_16_gon() -> None:
    """Withdrawal while pressed sideways into a corner (plant/scenes.py, "Receptacle holes"). The
    capsule+foot peg sits c / cos(22.5 deg) = 0.541 mm off-axis in the octagon (the 16-gon holds a
    cylinder at c = 0.5 mm). With the octagonal funnel the pull needed is the 16-gon cylinder's
    (friction of the sideways press); a 16-sided funnel over the octagon overhangs its corners
    and the foot catches on that edge (the reason the funnel is an octagon too). Measured
    (peg_medium, 20 mm deep, 20 mm/s; ~29 / ~69 N sideways): octagon 24.8 / 64.6 N, 16-gon
    cylinder 26.8 / 55.3 N, 16-sided funnel over the octagon 95.8 / 274.9 N."""
    task = InsertionTask.from_config()
    c = task.peg_clearance("peg_medium")
    sixteen = S.SceneOptions(peg_collision="cylinder", receptacle_segments=16, receptacle_rim_segments=16)
    hybrid = S.SceneOptions(receptacle_rim_segments=16)
    for push in (0.002, 0.005):  # driver 2 / 5 mm off-axis: ~29 / ~69 N against the wall (20 kN/m springs)
        off, pull, end = _pull_out_from_corner(task, "peg_medium", push)
        off16, pull16, end16 = _pull_out_from_corner(task, "peg_medium", push, sixteen)
        _, pull_hybrid, _ = _pull_out_from_corner(task, "peg_medium", push, hybrid)
        # corner of the octagon vs the 16-gon's; 5 um: contact penetration (measured 0.541 / 0.501)
        assert off == pytest.approx(c / math.cos(math.radians(22.5)), abs=5e-6)
        assert off16 == pytest.approx(c, abs=5e-6)
        assert end < 0.0 and end16 < 0.0  # both pulled out of the hole
        # friction of the press either way (measured ratio 0.93 / 1.17): within 1.5x, no catch;
        # the overhanging funnel needs 3.5-5x (measured), so this bound tells the two apart
        assert pull < 1.5 * pull16
        assert pull_hybrid > 2.5 * pull16


def test_hole_mouths_are_bevelled_at_45_degrees() -> None:
    """The chamfer boxes' inner faces lie on the cone from (hole radius, top - chamfer) to
    (hole radius + chamfer, top), and no box reaches above the receptacle's top; with
    chamfer = 0 the scene has no bevel at all."""
    task = InsertionTask.from_config()
    bevel = task.receptacle.chamfer
    assert bevel > 0.0  # configs/tasks/insertion.toml bevels the holes
    scene = S.build_insertion_scene(task, with_robot=False, peg_driver=True)
    m, d = scene.model, scene.data
    top = task.receptacle.top
    for i, p in enumerate(task.pegs):
        axis = task.hole_axis_pose(p.name)[:3, 3]
        r = task.hole_radius(p.name)
        for k in range(S.SceneOptions().receptacle_rim_segments):
            gid = m.geom(f"receptacle_hole{i}_chamfer_seg{k}").id
            R = d.geom_xmat[gid].reshape(3, 3)
            hx, _, hz = m.geom_size[gid]
            face_mid = d.geom_xpos[gid] - hx * R[:, 0]  # centre of the inner (cone) face
            radial = float(np.linalg.norm(face_mid[:2] - axis[:2]))
            # the face centre sits halfway down the cone, its normal points inward-up at 45 degrees
            assert radial == pytest.approx(r + 0.5 * bevel, abs=1e-12)
            assert face_mid[2] == pytest.approx(top - 0.5 * bevel, abs=1e-12)
            assert -R[2, 0] == pytest.approx(math.sqrt(0.5), abs=1e-12)
            assert 2 * hz == pytest.approx(bevel * math.sqrt(2.0), abs=1e-12)
            corners = [d.geom_xpos[gid] + R @ ((2 * np.array(sg) - 1) * m.geom_size[gid]) for sg in np.ndindex(2, 2, 2)]
            assert max(cz[2] for cz in corners) <= top + 1e-12
    sharp = InsertionTask.from_config()
    sharp = dataclasses.replace(sharp, receptacle=dataclasses.replace(sharp.receptacle, chamfer=0.0))
    flat = S.build_insertion_scene(sharp, with_robot=False, peg_driver=True)
    names = [flat.model.geom(g).name for g in range(flat.model.ngeom)]
    assert not any("chamfer" in n or "mouth" in n for n in names)


def test_scene_has_cameras_masses_and_friction() -> None:
    scene = S.build_gearbox_scene()
    m = scene.model
    task = scene.task
    assert m.cam_bodyid[m.camera(R.HEAD_CAMERA).id] == m.body("head_tilt_link").id
    assert m.cam_bodyid[m.camera(R.PERCEPTION_CAMERA).id] == 0
    for s in task.shafts:
        assert m.body(s.name).mass[0] == pytest.approx(s.mass)
        assert m.geom(f"{s.name}_geom").friction[0] == pytest.approx(task.friction)
    for g in task.gears:
        assert m.body(g.name).mass[0] == pytest.approx(g.mass)
    assert m.body("base_plate").jntnum[0] == 0  # fixture is static
    assert m.opt.timestep == pytest.approx(scene.robot.mujoco.timestep)


def test_bad_scene_inputs_are_refused() -> None:
    with pytest.raises(ParameterError, match="unknown part name 'peg_huge'"):
        S.build_insertion_scene(peg="peg_huge")
    with pytest.raises(ParameterError, match="rng must be a numpy.random.Generator"):
        S.sample_gearbox_layout(GearboxTask.from_config(), 42)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="no placement for part"):
        S.build_gearbox_scene(layout=Layout({"gear_large": (0.4, 0.2, 0.0)}))
    with pytest.raises(ParameterError, match="peg_driver"):
        S.build_insertion_scene(peg_driver=True)
    with pytest.raises(ParameterError, match="ring_segments"):
        S.SceneOptions(ring_segments=4)
    with pytest.raises(ParameterError, match="receptacle_segments"):
        S.SceneOptions(receptacle_segments=6)
    with pytest.raises(ParameterError, match="receptacle_rim_segments"):
        S.SceneOptions(receptacle_rim_segments=70)
    with pytest.raises(ParameterError, match="peg_collision"):
        S.SceneOptions(peg_collision="mesh")
    scene = S.build_arm_scene()
    with pytest.raises(ParameterError, match="unknown part name"):
        scene.part_pose("gear_large")


@pytest.mark.slow
def test_cameras_render_the_workspace() -> None:
    """Offscreen render (MUJOCO_GL=egl/osmesa) of the perception and head cameras: the overhead
    view is mostly table, the head view changes when the head tilts."""
    scene = S.build_gearbox_scene()
    try:
        renderer = mujoco.Renderer(scene.model, 240, 320)
    except Exception as exc:  # no GL context on this machine
        pytest.skip(f"no offscreen OpenGL: {exc}")
    renderer.update_scene(scene.data, camera=R.PERCEPTION_CAMERA)
    top = renderer.render().astype(float)
    table_rgb = np.array([0.75, 0.65, 0.5]) * 255
    centre = top[100:140, 60:120].reshape(-1, 3).mean(axis=0)
    # lighting scales brightness; the hue is the table's (cosine similarity of RGB directions)
    assert centre @ table_rgb / (np.linalg.norm(centre) * np.linalg.norm(table_rgb)) > 0.99
    renderer.update_scene(scene.data, camera=R.HEAD_CAMERA)
    level = renderer.render().astype(float)
    scene.data.qpos[scene.head_qadr[1]] = -0.8  # look down at the table (positive tilt = up)
    mujoco.mj_forward(scene.model, scene.data)
    renderer.update_scene(scene.data, camera=R.HEAD_CAMERA)
    down = renderer.render().astype(float)
    assert np.abs(down - level).mean() > 10.0
    renderer.close()
