#!/usr/bin/env python3
"""Writes scenes/robots/gr1t2_cart.urdf: the Fourier GR1T2 upper body with two Inspire hands on a
height-adjustable cart, with primitive collision shapes.

Every number comes from ../shared/reference/gr1-robot-and-sensors.md (GR1T2 basic URDF tables, mesh
bounding boxes, Inspire URDF tables); the right Inspire hand is typed in and the left one is its mirror
image in the hand's xz plane. Run it again after changing a number here; the URDF is the source the
simulator loads, this script only keeps its 90-odd elements consistent.
"""
import math
import sys

PI = math.pi


# ---------------------------------------------------------------- small rotation helpers
def rpy_to_mat(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def mat_to_rpy(m):
    sp = -m[2][0]
    sp = max(-1.0, min(1.0, sp))
    p = math.asin(sp)
    if abs(sp) < 0.999999:
        r = math.atan2(m[2][1], m[2][2])
        y = math.atan2(m[1][0], m[0][0])
    else:
        r = 0.0
        y = math.atan2(-m[0][1], m[1][1])
    return (r, p, y)


def mirror_y_mat(m):
    # M R M with M = diag(1, -1, 1)
    s = [1, -1, 1]
    return [[s[i] * m[i][j] * s[j] for j in range(3)] for i in range(3)]


def mirror_rpy(rpy):
    return mat_to_rpy(mirror_y_mat(rpy_to_mat(*rpy)))


def z_to_dir_rpy(d):
    """rpy of a rotation taking +z onto direction d (for capsules/cylinders along a segment)."""
    x, y, z = d
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    # rotate about the axis z x d by acos(z)
    ax, ay, az = -y, x, 0.0
    s = math.sqrt(ax * ax + ay * ay)
    c = z
    if s < 1e-12:
        return (0.0, 0.0, 0.0) if c > 0 else (PI, 0.0, 0.0)
    ax, ay = ax / s, ay / s
    ang = math.atan2(s, c)
    ca, sa = math.cos(ang), math.sin(ang)
    t = 1 - ca
    m = [
        [t * ax * ax + ca, t * ax * ay - sa * az, t * ax * az + sa * ay],
        [t * ax * ay + sa * az, t * ay * ay + ca, t * ay * az - sa * ax],
        [t * ax * az - sa * ay, t * ay * az + sa * ax, t * az * az + ca],
    ]
    return mat_to_rpy(m)


def f(v):
    return " ".join(("%.6g" % x) if abs(x) > 1e-12 else "0" for x in v)


# ---------------------------------------------------------------- inertia helpers
def box_inertia(m, sx, sy, sz):
    return (m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12, 0, 0, 0)


def capsule_inertia_z(m, r, length):
    # solid cylinder approximation of a capsule along z, length = cylinder part + 2r
    h = length
    ixx = m * (3 * r * r + h * h) / 12
    return (ixx, ixx, m * r * r / 2, 0, 0, 0)


out = []


def emit(s):
    out.append(s)


def inertial_xml(mass, com, inertia):
    ixx, iyy, izz, ixy, ixz, iyz = inertia
    return (
        f'    <inertial>\n      <origin xyz="{f(com)}" rpy="0 0 0"/>\n      <mass value="{mass:.6g}"/>\n'
        f'      <inertia ixx="{ixx:.6g}" ixy="{ixy:.6g}" ixz="{ixz:.6g}" iyy="{iyy:.6g}" iyz="{iyz:.6g}" izz="{izz:.6g}"/>\n'
        f"    </inertial>\n"
    )


def geom_xml(kind, shape):
    """shape: ('box', center, size) | ('capsule', p0, p1, r) | ('sphere', center, r) | ('cylinder', center, rpy, r, l)"""
    if shape[0] == "box":
        _, c, size = shape
        g = f'<box size="{f(size)}"/>'
        origin = f'<origin xyz="{f(c)}" rpy="0 0 0"/>'
    elif shape[0] == "capsule":
        _, p0, p1, r = shape
        d = [b - a for a, b in zip(p0, p1)]
        length = math.sqrt(sum(x * x for x in d))
        c = [(a + b) / 2 for a, b in zip(p0, p1)]
        g = f'<capsule radius="{r:.6g}" length="{length:.6g}"/>'
        origin = f'<origin xyz="{f(c)}" rpy="{f(z_to_dir_rpy(d))}"/>'
    elif shape[0] == "sphere":
        _, c, r = shape
        g = f'<sphere radius="{r:.6g}"/>'
        origin = f'<origin xyz="{f(c)}" rpy="0 0 0"/>'
    elif shape[0] == "cylinder":
        _, c, rpy, r, l = shape
        g = f'<cylinder radius="{r:.6g}" length="{l:.6g}"/>'
        origin = f'<origin xyz="{f(c)}" rpy="{f(rpy)}"/>'
    else:
        raise ValueError(shape)
    return f"    <{kind}>\n      {origin}\n      <geometry>{g}</geometry>\n    </{kind}>\n"


def link(name, mass=None, com=(0, 0, 0), inertia=None, shapes=(), material=None):
    s = f'  <link name="{name}">\n'
    if mass is not None:
        s += inertial_xml(mass, com, inertia)
    for sh in shapes:
        s += geom_xml("visual", sh).replace("</geometry>", "</geometry>" + (f'\n      <material name="{material}"/>' if material else ""))
        s += geom_xml("collision", sh)
    s += "  </link>\n"
    emit(s)


def joint(name, jtype, parent, child, xyz, rpy=(0, 0, 0), axis=None, lower=None, upper=None, effort=None, vel=None, mimic=None):
    s = f'  <joint name="{name}" type="{jtype}">\n    <origin xyz="{f(xyz)}" rpy="{f(rpy)}"/>\n'
    s += f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
    if axis is not None:
        s += f'    <axis xyz="{f(axis)}"/>\n'
    if lower is not None:
        s += f'    <limit lower="{lower:.6g}" upper="{upper:.6g}" effort="{effort:.6g}" velocity="{vel:.6g}"/>\n'
    if mimic is not None:
        s += f'    <mimic joint="{mimic[0]}" multiplier="{mimic[1]:.6g}" offset="0"/>\n'
    s += "  </joint>\n"
    emit(s)


def aabb_box(lo, hi, shrink=0.9):
    c = [(a + b) / 2 for a, b in zip(lo, hi)]
    size = [(b - a) * shrink for a, b in zip(lo, hi)]
    return ("box", c, size)


def mirror_aabb(lo, hi):
    return ([lo[0], -hi[1], lo[2]], [hi[0], -lo[1], hi[2]])


# ---------------------------------------------------------------- the robot
emit('<?xml version="1.0"?>\n')
emit("<!-- Generated by tools/gen_gr1t2_cart_urdf.py from ../shared/reference/gr1-robot-and-sensors.md. -->\n")
emit("<!-- Fourier GR1T2 upper body (no legs) on a height-adjustable cart, two Inspire RH56 hands, head L515. -->\n")
emit('<robot name="gr1t2_cart">\n')
for mat, rgba in [("cart_grey", "0.35 0.36 0.38 1"), ("shell_white", "0.92 0.92 0.90 1"), ("joint_dark", "0.18 0.18 0.20 1"), ("hand_black", "0.12 0.12 0.13 1"), ("camera_black", "0.05 0.05 0.05 1")]:
    emit(f'  <material name="{mat}"><color rgba="{rgba}"/></material>\n')

# Cart: a base on the floor and a telescoping column; the lift joint sets the pelvis height above the
# floor. No public figure exists; 0.70-1.30 m covers seated-to-standing table work (reference section 5).
link("cart_link", 40.0, (0, 0, 0.3), (2.0, 2.0, 1.5, 0, 0, 0),
     [("box", (-0.20, 0, 0.06), (0.55, 0.50, 0.12)), ("box", (-0.16, 0, 0.40), (0.14, 0.14, 0.56))], "cart_grey")
joint("cart_lift_joint", "prismatic", "cart_link", "base_link", (0, 0, 0), axis=(0, 0, 1), lower=0.70, upper=1.30, effort=2000, vel=0.08)

link("base_link", 3.96, (-0.06032, -9.9e-5, -0.008574), (0.04109, 0.01336, 0.04269, -6e-6, -0.001996, -9e-6),
     [aabb_box((-0.149, -0.173, -0.095), (0.075, 0.172, 0.078))], "shell_white")
joint("waist_yaw_joint", "revolute", "base_link", "waist_yaw_link", (0, 0, 0), axis=(0, 0, 1), lower=-1.05, upper=1.05, effort=65, vel=9.8)
link("waist_yaw_link", 1.66, (-0.00152, -0.00691, 0.05223), (0.003573, 0.0031429, 0.0023119, 1.476e-05, 5.805e-05, 0.00039781),
     [aabb_box((-0.073, -0.074, 0.028), (0.073, 0.074, 0.133))], "joint_dark")
joint("waist_pitch_joint", "revolute", "waist_yaw_link", "waist_pitch_link", (0, 0, 0.0869), axis=(0, 1, 0), lower=-0.52, upper=1.22, effort=65, vel=9.8)
link("waist_pitch_link", 1.54, (0.004581, -0.004697, 0.04034), (0.0046064, 0.0045722, 0.0018747, -2.297e-05, -0.00026084, -0.00024591),
     [aabb_box((-0.046, -0.049, -0.046), (0.048, 0.046, 0.127))], "joint_dark")
joint("waist_roll_joint", "revolute", "waist_pitch_link", "waist_roll_link", (0.00525, -0.0005, 0.081), axis=(1, 0, 0), lower=-0.7, upper=0.7, effort=65, vel=9.8)
link("waist_roll_link", 0.96, (0.00823, 0.00004, 0.01227), (0.00100959, 0.00130981, 0.00116922, 4.9e-7, 9.99e-5, -5.3e-7),
     [aabb_box((-0.054, -0.042, -0.031), (0.052, 0.043, 0.065))], "joint_dark")
joint("torso_joint", "fixed", "waist_roll_link", "torso_link", (-0.00225, 0.00057443, 0.16035))
link("torso_link", 5.67, (-0.01325, 0.000292, 0.009517), (0.04082, 0.03729, 0.03397, -2e-6, -0.00047, -1.4e-5),
     [aabb_box((-0.155, -0.144, -0.216), (0.129, 0.144, 0.173))], "shell_white")

# Head (T2 order roll -> pitch -> yaw) and the L515 on the head shell.
joint("head_roll_joint", "revolute", "torso_link", "head_roll_link", (0.002, 0.0005184, 0.14465), axis=(1, 0, 0), lower=-0.35, upper=0.35, effort=5.25, vel=15.08)
link("head_roll_link", 0.01, (0.00425, 0, 0), (4.3e-7, 4.4e-7, 7.2e-7, 0, 0, 0))
joint("head_pitch_joint", "revolute", "head_roll_link", "head_pitch_link", (0, 0, 0), axis=(0, 1, 0), lower=-0.87, upper=0.87, effort=5.25, vel=15.08)
link("head_pitch_link", 0.06, (-0.0021765, -4.18e-07, 0.017509), (2.509e-05, 1.707e-05, 2.462e-05, 0, -1.3e-06, 0))
joint("head_yaw_joint", "revolute", "head_pitch_link", "head_yaw_link", (0, 0, 0.0513), axis=(0, 0, 1), lower=-2.71, upper=2.71, effort=5.25, vel=15.08)
link("head_yaw_link", 1.58, (0.02710, -0.00206, 0.09577), (7.54439e-3, 0.01013433, 5.65975e-3, 7.210e-5, 9.5183e-4, 5.051e-5),
     [("sphere", (0.0165, -0.0015, 0.089), 0.108)], "shell_white")
# The L515 mount pose is unpublished (reference 7.9): the camera sits on the face, tilted 0.55 rad down
# so that, with the head pitched 0.35 rad, the workspace in front of the hands lies within 1 m (iDP3 crop).
joint("head_camera_joint", "fixed", "head_yaw_link", "head_camera_link", (0.118, 0, 0.085), rpy=(0, 0.55, 0))
link("head_camera_link", 0.1, (0, 0, 0), (3e-5, 3e-5, 3e-5, 0, 0, 0), [("cylinder", (0, 0, 0), (0, PI / 2, 0), 0.0305, 0.026)], "camera_black")
joint("head_camera_optical_joint", "fixed", "head_camera_link", "head_camera_optical_frame", (0.013, 0, 0), rpy=(-PI / 2, 0, -PI / 2))
link("head_camera_optical_frame")

# Arms.
ARM = {
    "left": dict(s=1, pitch_rpy=0.43275, roll_lim=(-0.57, 2.53), wroll_lim=(-0.87, 0.96),
                 inert=dict(
                     upper_arm_pitch=(0.82, (0.0033, 0.05361, -0.00011), (2.04209e-3, 5.02e-4, 1.98176e-3, -1.0845e-4, -5.7e-6, -2.88e-6)),
                     upper_arm_roll=(0.61, (0.005026, 0.01740, -0.02398), (0.0010175, 0.00080346, 0.00056524, 8.5e-07, -2.686e-05, 0.00031013)),
                     upper_arm_yaw=(0.54, (-1.7e-5, -0.0002, -0.08761), (0.0035571, 0.003544, 0.00026034, -1.6e-07, -7.1e-07, 4.560e-05)),
                     lower_arm_pitch=(0.33, (0, 0.008102, -0.02528), (0.00029558, 0.000287, 0.00011171, 2e-08, 7e-08, -5.014e-05)),
                     hand_yaw=(0.99, (0.00044, 0.00196, -0.07313), (0.0026215, 0.0025491, 0.00049784, 1.29e-06, 6.12e-06, -1.585e-05)),
                     hand_pitch=(0.05, (0, 0.00567, -0.00938), (1.065e-5, 1.947e-5, 2.011e-5, 0, 0, -1.1e-6)))),
    "right": dict(s=-1, pitch_rpy=-0.43275, roll_lim=(-2.53, 0.57), wroll_lim=(-0.96, 0.87),
                  inert=dict(
                      upper_arm_pitch=(0.82, (0.00338, -0.05364, 0.00021), (0.0020452, 0.00050607, 0.0019775, 0.00011066, -3.5e-07, -3.27e-06)),
                      upper_arm_roll=(0.61, (0.004503, -0.0174, -0.02398), (0.0010174, 0.0008033, 0.00056542, -8.4e-07, -2.687e-05, -0.00031043)),
                      upper_arm_yaw=(0.54, (-1e-5, 0.0002, -0.08761), (0.0035706, 0.0035441, 0.00026029, 3e-08, 7e-08, -4.555e-05)),
                      lower_arm_pitch=(0.33, (0, -0.008102, -0.02528), (0.00029558, 0.000287, 0.000112, 2e-08, -7e-08, 5.014e-05)),
                      hand_yaw=(0.99, (0.00047, -0.00196, -0.07239), (0.0025979, 0.0025255, 0.00049776, 3.47e-06, 2.86e-06, 1.62e-05)),
                      hand_pitch=(0.05, (0, -0.00567, -0.00938), (1.065e-5, 1.96e-5, 2.022e-5, 0, 0, 1.1e-6)))),
}

# Right Inspire hand, R_hand_base_link frame (reference 2.2). Fingers along -z, palm normal +-y.
# (name, parent, xyz, rpy, axis, lower, upper, effort, velocity, mimic)
# Effort: the datasheet's fingertip forces (about 10 N, thumb 15 N) times the finger lengths; velocity:
# a full close in about 0.6 s. The URDF's own 1 / 0.5 are placeholders (reference 2.2).
HAND_R = [
    ("thumb_proximal_yaw", "hand_base_link", (0.02045, 0.01696, -0.0691), (0, 3.1416, 0), (0, 0, -1), -0.1, 1.3, 1.0, 3.0, None),
    ("thumb_proximal_pitch", "thumb_proximal_base", (-0.0088099, 0.010892, -0.00925), (1.5708, 0, 2.8587), (0, 0, 1), -0.1, 0.6, 1.5, 3.0, None),
    ("thumb_intermediate", "thumb_proximal", (0.04407, 0.034553, -0.0008), (0, 0, 0), (0, 0, 1), 0.0, 0.8, 1.5, 5.0, ("thumb_proximal_pitch", 1.6)),
    ("thumb_distal", "thumb_intermediate", (0.020248, 0.010156, -0.0012), (0, 0, 0), (0, 0, 1), 0.0, 1.2, 1.5, 7.0, ("thumb_proximal_pitch", 2.4)),
    ("index_proximal", "hand_base_link", (0.032268, 0.00028533, -0.13653), (-1.5359, 0, -1.5708), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, None),
    ("index_intermediate", "index_proximal", (-0.0026138, 0.032026, -0.001), (0, 0, 0), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, ("index_proximal", 1.0)),
    ("middle_proximal", "hand_base_link", (0.01295, 0.00028533, -0.1371), (-1.5708, 0, -1.5708), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, None),
    ("middle_intermediate", "middle_proximal", (-0.0024229, 0.032041, -0.001), (0, 0, 0), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, ("middle_proximal", 1.0)),
    ("ring_proximal", "hand_base_link", (-0.0062872, 0.00028533, -0.13691), (-1.6232, 0, -1.5708), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, None),
    ("ring_intermediate", "ring_proximal", (-0.0024229, 0.032041, -0.001), (0, 0, 0), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, ("ring_proximal", 1.0)),
    ("pinky_proximal", "hand_base_link", (-0.025488, 0.00028533, -0.13571), (-1.6739, 0, -1.5708), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, None),
    ("pinky_intermediate", "pinky_proximal", (-0.0024229, 0.032041, -0.001), (0, 0, 0), (0, 0, 1), 0.0, 1.7, 0.7, 3.0, ("pinky_proximal", 1.0)),
]
# Finger link geometry: segment from the link origin to its child joint or tip (link frame), radius.
TIPS = {"thumb_distal": (0.015, 0.013, -0.004), "index_intermediate": (-0.005, 0.04, -0.004), "middle_intermediate": (-0.005, 0.045, -0.004),
        "ring_intermediate": (-0.002, 0.04, -0.004), "pinky_intermediate": (-0.002, 0.032, -0.004)}
CHILD_OF = {j[1]: j for j in HAND_R}
# The whole hand weighs 0.54 kg (datasheet, reference 2.4); the URDF's 0.19 kg is not used.
FINGER_MASS = {"thumb_proximal_base": 0.006, "thumb_proximal": 0.014, "thumb_intermediate": 0.009, "thumb_distal": 0.008,
               "index_proximal": 0.013, "index_intermediate": 0.010, "middle_proximal": 0.013, "middle_intermediate": 0.011,
               "ring_proximal": 0.013, "ring_intermediate": 0.010, "pinky_proximal": 0.011, "pinky_intermediate": 0.009}
PALM_MASS = 0.54 - sum(FINGER_MASS.values())
RADIUS = {"thumb_proximal": 0.0085, "thumb_intermediate": 0.008, "thumb_distal": 0.0075}


def hand_link_segment(name):
    child = CHILD_OF.get(name)
    if child is not None:
        return child[2]
    return TIPS.get(name)


def emit_hand(side):
    s = ARM[side]["s"]
    P = side[0].upper() + "_"
    pre = f"{side}_"
    mir = (lambda v: (v[0], -v[1], v[2])) if s > 0 else (lambda v: v)
    mrpy = mirror_rpy if s > 0 else (lambda r: r)
    # Axis of a mirrored revolute joint: -M a keeps "positive q closes the finger" on both hands.
    maxis = (lambda a: (-a[0], a[1], -a[2])) if s > 0 else (lambda a: a)
    joint(f"{pre}hand_base_joint", "fixed", f"{pre}hand_pitch_link", f"{P}hand_base_link", (0, 0, -0.022))
    lo, hi = (-0.043, -0.027, -0.142), (0.039, 0.027, 0.0)
    if s > 0:
        lo, hi = mirror_aabb(lo, hi)
    palm_box = ("box", tuple((a + b) / 2 for a, b in zip(lo, hi)), (0.078, 0.050, 0.134))
    link(f"{P}hand_base_link", PALM_MASS, mir((-0.002, 0.0025, -0.066)), box_inertia(PALM_MASS, 0.082, 0.055, 0.142), [palm_box], "hand_black")
    for (name, parent, xyz, rpy, axis, lo_, up_, eff, vel, mimic) in HAND_R:
        parent_name = f"{P}{parent}"
        child = f"{P}{name}" if not name.endswith("proximal_yaw") else f"{P}thumb_proximal_base"
        if name == "thumb_proximal_pitch":
            child = f"{P}thumb_proximal"
        joint(f"{P}{name}_joint", "revolute", parent_name, child, mir(xyz), mrpy(rpy), maxis(axis), lo_, up_, eff, vel,
              (f"{P}{mimic[0]}_joint", mimic[1]) if mimic else None)
        lname = child[len(P):]
        m = FINGER_MASS[lname]
        seg = hand_link_segment(lname)
        if seg is None:  # thumb_proximal_base: a small block
            link(child, m, (0, 0, 0), box_inertia(m, 0.02, 0.02, 0.02), [("box", (0, 0, 0), (0.016, 0.016, 0.016))], "hand_black")
            continue
        seg = mir(seg)
        r = RADIUS.get(lname, 0.007)
        length = math.sqrt(sum(x * x for x in seg))
        ixx, iyy, izz, _, _, _ = capsule_inertia_z(m, r, length)
        # Inertia of a segment along direction u: I = izz u u^T + ixx (1 - u u^T); keep the diagonal.
        u = [x / length for x in seg]
        diag = [izz * u[i] * u[i] + ixx * (1 - u[i] * u[i]) for i in range(3)]
        off = [(izz - ixx) * u[0] * u[1], (izz - ixx) * u[0] * u[2], (izz - ixx) * u[1] * u[2]]
        inertia = (diag[0], diag[1], diag[2], off[0], off[1], off[2])
        com = tuple(x / 2 for x in seg)
        link(child, m, com, inertia, [("capsule", (0, 0, 0), seg, r)], "hand_black")


def emit_arm(side):
    a = ARM[side]
    s = a["s"]
    pre = f"{side}_"
    I = a["inert"]
    joint(f"{pre}shoulder_pitch_joint", "revolute", "torso_link", f"{pre}upper_arm_pitch_link", (0, s * 0.10128, 0.046651), (a["pitch_rpy"], 0, 0), (0, 1, 0), -2.79, 1.92, 38.46, 6.28)
    lo, hi = (-0.037, 0.027, -0.037), (0.037, 0.132, 0.037)
    if s < 0:
        lo, hi = mirror_aabb(lo, hi)
    link(f"{pre}upper_arm_pitch_link", *I["upper_arm_pitch"], [aabb_box(lo, hi)], "joint_dark")
    joint(f"{pre}shoulder_roll_joint", "revolute", f"{pre}upper_arm_pitch_link", f"{pre}upper_arm_roll_link", (0, s * 0.09515, 0), (-a["pitch_rpy"], 0, 0), (1, 0, 0), *a["roll_lim"], 38.46, 6.28)
    lo, hi = (-0.033, -0.037, -0.092), (0.038, 0.071, 0.037)
    if s < 0:
        lo, hi = mirror_aabb(lo, hi)
    link(f"{pre}upper_arm_roll_link", *I["upper_arm_roll"], [aabb_box(lo, hi)], "joint_dark")
    joint(f"{pre}shoulder_yaw_joint", "revolute", f"{pre}upper_arm_roll_link", f"{pre}upper_arm_yaw_link", (0, s * 0.04, -0.0709), axis=(0, 0, 1), lower=-2.97, upper=2.97, effort=30.3, vel=5.24)
    link(f"{pre}upper_arm_yaw_link", *I["upper_arm_yaw"], [("capsule", (0, 0, -0.026), (0, 0, -0.176), 0.031)], "shell_white")
    joint(f"{pre}elbow_pitch_joint", "revolute", f"{pre}upper_arm_yaw_link", f"{pre}lower_arm_pitch_link", (0, s * 0.0010503, -0.1786), axis=(0, 1, 0), lower=-2.27, upper=2.27, effort=30.3, vel=5.24)
    lo, hi = (-0.026, -0.026, -0.077), (0.026, 0.034, 0.026)
    if s < 0:
        lo, hi = mirror_aabb(lo, hi)
    link(f"{pre}lower_arm_pitch_link", *I["lower_arm_pitch"], [aabb_box(lo, hi)], "joint_dark")
    joint(f"{pre}wrist_yaw_joint", "revolute", f"{pre}lower_arm_pitch_link", f"{pre}hand_yaw_link", (0, 0, -0.05945), axis=(0, 0, 1), lower=-2.97, upper=2.97, effort=13.17, vel=16.55)
    link(f"{pre}hand_yaw_link", *I["hand_yaw"], [("capsule", (0, 0, -0.029), (0, 0, -0.168), 0.034)], "shell_white")
    joint(f"{pre}wrist_roll_joint", "revolute", f"{pre}hand_yaw_link", f"{pre}hand_roll_link", (0, 0, -0.19115), axis=(1, 0, 0), lower=a["wroll_lim"][0], upper=a["wroll_lim"][1], effort=5.25, vel=15.08)
    link(f"{pre}hand_roll_link", 0.005, (0, 0, 0), (7e-8, 3.5e-7, 3.5e-7, 0, 0, 0))
    joint(f"{pre}wrist_pitch_joint", "revolute", f"{pre}hand_roll_link", f"{pre}hand_pitch_link", (0, 0, 0), axis=(0, 1, 0), lower=-0.61, upper=0.61, effort=5.25, vel=15.08)
    lo, hi = (-0.028, -0.023, -0.029), (0.028, 0.023, 0.007)
    link(f"{pre}hand_pitch_link", *I["hand_pitch"], [aabb_box(lo, hi)], "joint_dark")
    joint(f"{pre}end_effector_joint", "fixed", f"{pre}hand_pitch_link", f"{pre}end_effector_link", (0, 0, -0.023))
    link(f"{pre}end_effector_link")
    emit_hand(side)


emit_arm("left")
emit_arm("right")
emit("</robot>\n")

path = sys.argv[1] if len(sys.argv) > 1 else "scenes/robots/gr1t2_cart.urdf"
with open(path, "w") as fh:
    fh.write("".join(out))
print(f"wrote {path}")
