#!/usr/bin/env python3
"""MuJoCo peer benchmark: runs the same robot and the same joint-target trajectory as the Rust/Rapier
simulator in MuJoCo, and reports MuJoCo's step rate and joint tracking error.

Usage:
    python3 bench/mujoco_peer.py --spec SPEC.json [--out RESULT.json]

What it measures
----------------
* ``mujoco_steps_per_s``: physics steps per second of MuJoCo's compiled loop,
  ``mujoco.rollout.rollout`` with the control sequence precomputed for every step, single thread,
  best of 3 (only the rollout call is timed). Falls back to the Python-loop rate if ``mujoco.rollout``
  is unavailable.
* ``mujoco_python_loop_steps_per_s``: a plain Python loop of ``mj_step`` with ``data.ctrl`` set each
  step (the loop also records qpos and ncon; the tracking error is computed from this run).
* ``tracking_rms_rad``: RMS of ``qpos_j - ref_j`` pooled over the ``tracked`` joints and all steps with
  ``t >= rms_from``; ``tracking_worst_joint`` / ``tracking_worst_rms_rad``: the tracked joint with the
  largest RMS.
* ``mean_contacts``: mean ``data.ncon`` over the steps of the Python-loop run.

The model
---------
The URDF is parsed here (MuJoCo's own URDF importer is not used: it does not know the ``<capsule>``
extension and treats ``<mimic>`` differently) and turned into MJCF:

* bodies follow the kinematic tree; body pos/quat = joint origin (URDF rpy: R = Rz(y) Ry(p) Rx(r));
  fixed joints become jointless (welded) child bodies; prismatic joints are held fixed, the
  ``cart_lift_joint`` at ``spec.cart.lift`` along its axis (others at 0);
* ``<inertial pos mass fullinertia>`` from the URDF inertials (rotated into the link frame when the
  inertial origin has an rpy); links without an inertial get no mass (jointless ones only; a moving
  massless body gets 1e-6 kg);
* revolute -> limited hinge (no damping, no armature), continuous -> unlimited hinge; every joint,
  mimic ones included, is an independent hinge (the spec actuates the mimic joints itself);
* collision geoms box / sphere / cylinder / capsule (URDF capsule ``length`` = the cylinder part);
  robot geoms contype=2 conaffinity=1, environment geoms contype=1 conaffinity=3 (robot-robot contacts
  off, robot-environment on); sliding friction ``spec.scene.friction`` (default 0.8);
* ``timestep = spec.dt``, implicitfast integrator, gravity -9.81 z, ``gravcomp="1"`` on base_link and
  every body below it (MuJoCo's equivalent of the Rust side's gravity feed-forward);
* one ``<position>`` actuator per joint in ``spec.joints``: kp, kv = kd, forcerange = +-effort;
* environment: floor plane at z = 0, the table box, free cylinder objects; the cart (root link,
  welded to the world) at (cart.x, cart.y, 0) rotated by cart.yaw about z.

The spec (written by the Rust side; the contract)
-------------------------------------------------
::

    {"urdf": "/abs/path/gr1t2_cart.urdf",
     "dt": 0.0020833, "control_dt": 0.0666667, "seconds": 10.0,
     "cart": {"x": 0.0, "y": 0.0, "yaw": 0.0, "lift": 0.9},
     "scene": {"friction": 0.8,
               "table": {"center": [0.6, 0.0, 0.73], "half_extents": [0.4, 0.6, 0.02]},
               "objects": [{"name": "cup", "pos": [0.45, -0.1, 0.80], "radius": 0.035,
                            "half_height": 0.045, "mass": 0.08}]},
     "joints": [{"name": "waist_yaw_joint", "kp": 1000.0, "kd": 60.0, "effort": 65.0, "q0": 0.0}, ...],
     "targets": [[one value per entry of "joints"], ...],   # one row per control tick
     "tracked": ["left_shoulder_pitch_joint", ...],
     "rms_from": 1.0}

``scene``, ``scene.table`` and ``scene.objects`` are optional. Steps: ``N = round(seconds / dt)``.
Reference: after physics step i the time is ``t = (i + 1) * dt``; the tick is
``k = floor(t / control_dt)`` (clamped to the last row; a small tolerance absorbs float round-off at
tick boundaries), ``prev = targets[k - 1]`` (``q0`` for k = 0), ``tgt = targets[k]``,
``s = (t - k * control_dt) / control_dt``, ``ref = prev + (tgt - prev) * s``,
``vref = (tgt - prev) / control_dt``, and the ctrl applied during step i is
``ctrl = ref + (kd / kp) * vref``. The run starts at qpos = q0 for the listed joints (0 elsewhere),
zero velocity, after ``mj_forward``. ``err_j = qpos_j - ref_j`` after every step.

Output (one JSON line on stdout, also written to --out):
``{"available": true, "mujoco_version", "dt", "steps", "mujoco_steps_per_s",
"mujoco_python_loop_steps_per_s", "realtime_factor" (= mujoco_steps_per_s * dt), "tracking_rms_rad",
"tracking_worst_joint", "tracking_worst_rms_rad", "mean_contacts", "n_dof" (model.nv)}``.
If ``import mujoco`` fails: ``{"available": false, "reason": "..."}`` and exit 0.
A missing or malformed spec or URDF, or a spec joint that is not a revolute joint of the URDF: message
on stderr and exit 2. Non-finite numbers (a diverged run) are written as null.

Python 3.11, mujoco + numpy + stdlib only.
"""
import argparse
import json
import math
import os
import sys
import time
import xml.etree.ElementTree as ET

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
ENV_CONTYPE, ENV_CONAFFINITY = 1, 3
LIFT_JOINT = "cart_lift_joint"
GRAVCOMP_ROOT = "base_link"
TINY_MASS = 1e-6


class SpecError(Exception):
    """A problem with the spec or the URDF: reported on stderr, exit code 2."""


# ---------------------------------------------------------------- small math (stdlib only)
def rpy_to_quat(r, p, y):
    """URDF rpy (R = Rz(y) Ry(p) Rx(r)) -> MuJoCo quaternion (w, x, y, z)."""
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


def rpy_to_mat(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def fmt(v):
    return " ".join("%.9g" % x for x in v)


# ---------------------------------------------------------------- spec and URDF parsing
def _num(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpecError(f"spec: {what} must be a finite number, got {value!r}")
    return float(value)


def _vec(value, n, what):
    if not isinstance(value, list) or len(value) != n:
        got = f"a list of {len(value)}" if isinstance(value, list) else repr(value)
        raise SpecError(f"spec: {what} must be a list of {n} numbers, got {got}")
    return [_num(x, f"{what}[{i}]") for i, x in enumerate(value)]


def _req(d, key, where):
    if not isinstance(d, dict) or key not in d:
        raise SpecError(f"spec: missing field {where}{key!r}")
    return d[key]


def load_spec(path):
    try:
        with open(path) as fh:
            spec = json.load(fh)
    except FileNotFoundError:
        raise SpecError(f"spec file not found: {path}")
    except (OSError, json.JSONDecodeError) as e:
        raise SpecError(f"cannot read spec {path}: {e}")
    if not isinstance(spec, dict):
        raise SpecError("spec: top level must be a JSON object")
    urdf = _req(spec, "urdf", "")
    if not isinstance(urdf, str):
        raise SpecError("spec: 'urdf' must be a path string")
    out = {"urdf": urdf}
    for key in ("dt", "control_dt", "seconds"):
        out[key] = _num(_req(spec, key, ""), key)
        if out[key] <= 0:
            raise SpecError(f"spec: {key} must be > 0")
    out["rms_from"] = _num(_req(spec, "rms_from", ""), "rms_from")
    cart = _req(spec, "cart", "")
    out["cart"] = {k: _num(_req(cart, k, "cart."), f"cart.{k}") for k in ("x", "y", "yaw", "lift")}

    scene = spec.get("scene") or {}
    if not isinstance(scene, dict):
        raise SpecError("spec: 'scene' must be an object")
    sc = {"friction": _num(scene.get("friction", 0.8), "scene.friction"), "table": None, "objects": []}
    if scene.get("table") is not None:
        t = scene["table"]
        sc["table"] = {"center": _vec(_req(t, "center", "scene.table."), 3, "scene.table.center"),
                       "half_extents": _vec(_req(t, "half_extents", "scene.table."), 3, "scene.table.half_extents")}
    objs = scene.get("objects") or []
    if not isinstance(objs, list):
        raise SpecError("spec: scene.objects must be a list")
    for i, o in enumerate(objs):
        w = f"scene.objects[{i}]."
        sc["objects"].append({
            "name": str(o.get("name", f"object{i}")) if isinstance(o, dict) else None,
            "pos": _vec(_req(o, "pos", w), 3, w + "pos"),
            "radius": _num(_req(o, "radius", w), w + "radius"),
            "half_height": _num(_req(o, "half_height", w), w + "half_height"),
            "mass": _num(_req(o, "mass", w), w + "mass"),
        })
    out["scene"] = sc

    joints = _req(spec, "joints", "")
    if not isinstance(joints, list) or not joints:
        raise SpecError("spec: 'joints' must be a non-empty list")
    out["joints"] = []
    seen = set()
    for i, j in enumerate(joints):
        w = f"joints[{i}]."
        name = _req(j, "name", w)
        if not isinstance(name, str):
            raise SpecError(f"spec: {w}name must be a string")
        if name in seen:
            raise SpecError(f"spec: joint {name!r} listed twice")
        seen.add(name)
        e = {"name": name}
        for k in ("kp", "kd", "effort", "q0"):
            e[k] = _num(_req(j, k, w), w + k)
        if e["kp"] <= 0:
            raise SpecError(f"spec: {w}kp must be > 0 (ctrl folds kd/kp * vref into the target)")
        out["joints"].append(e)

    targets = _req(spec, "targets", "")
    if not isinstance(targets, list) or not targets:
        raise SpecError("spec: 'targets' must be a non-empty list of rows")
    n = len(out["joints"])
    out["targets"] = [_vec(row, n, f"targets[{k}]") for k, row in enumerate(targets)]

    tracked = _req(spec, "tracked", "")
    if not isinstance(tracked, list) or not tracked or not all(isinstance(x, str) for x in tracked):
        raise SpecError("spec: 'tracked' must be a non-empty list of joint names")
    missing = [x for x in tracked if x not in seen]
    if missing:
        raise SpecError(f"spec: tracked joints not in spec.joints: {missing}")
    out["tracked"] = tracked
    return out


def _xyz(el, attr, default="0 0 0"):
    if el is None:
        return [float(x) for x in default.split()]
    try:
        v = [float(x) for x in el.get(attr, default).split()]
    except ValueError:
        raise SpecError(f"URDF: bad {attr}={el.get(attr)!r}")
    if len(v) != 3:
        raise SpecError(f"URDF: {attr} must have 3 numbers, got {el.get(attr)!r}")
    return v


def _fattr(el, attr, what, default=None):
    v = el.get(attr) if el is not None else None
    if v is None:
        if default is None:
            raise SpecError(f"URDF: {what} lacks {attr}")
        return default
    try:
        return float(v)
    except ValueError:
        raise SpecError(f"URDF: {what} {attr}={v!r} is not a number")


def load_urdf(path):
    """-> (links: name -> dict, joints: list of dict, root link name)."""
    if not os.path.isfile(path):
        raise SpecError(f"URDF not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SpecError(f"URDF {path} is not valid XML: {e}")
    if root.tag != "robot":
        raise SpecError(f"URDF {path}: root element is <{root.tag}>, expected <robot>")
    links = {}
    for le in root.findall("link"):
        name = le.get("name")
        if not name:
            raise SpecError("URDF: <link> without a name")
        inertial = None
        ie = le.find("inertial")
        if ie is not None:
            org = ie.find("origin")
            mass = _fattr(ie.find("mass"), "value", f"link {name} mass")
            it = ie.find("inertia")
            if it is None:
                raise SpecError(f"URDF: link {name} inertial lacks <inertia>")
            I = {k: _fattr(it, k, f"link {name} inertia") for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
            inertial = {"pos": _xyz(org, "xyz"), "rpy": _xyz(org, "rpy"), "mass": mass, "I": I}
        geoms = []
        for ce in le.findall("collision"):
            org = ce.find("origin")
            ge = ce.find("geometry")
            if ge is None or len(ge) == 0:
                raise SpecError(f"URDF: link {name} has a <collision> without geometry")
            shape = ge[0]
            what = f"link {name} {shape.tag}"
            g = {"type": shape.tag, "pos": _xyz(org, "xyz"), "rpy": _xyz(org, "rpy")}
            if shape.tag == "box":
                if shape.get("size") is None:
                    raise SpecError(f"URDF: {what} lacks size")
                g["size"] = [0.5 * s for s in _xyz(shape, "size")]
            elif shape.tag == "sphere":
                g["size"] = [_fattr(shape, "radius", what)]
            elif shape.tag in ("cylinder", "capsule"):
                g["size"] = [_fattr(shape, "radius", what), 0.5 * _fattr(shape, "length", what)]
            else:
                print(f"mujoco_peer: warning: {what} collision shape not supported, skipped", file=sys.stderr)
                continue
            geoms.append(g)
        links[name] = {"name": name, "inertial": inertial, "geoms": geoms}
    joints = []
    child_of = {}
    for je in root.findall("joint"):
        name, jtype = je.get("name"), je.get("type")
        pe, ce = je.find("parent"), je.find("child")
        if not name or pe is None or ce is None:
            raise SpecError("URDF: <joint> without name, parent or child")
        parent, child = pe.get("link"), ce.get("link")
        if parent not in links or child not in links:
            raise SpecError(f"URDF: joint {name} connects unknown links {parent!r} -> {child!r}")
        if child in child_of:
            raise SpecError(f"URDF: link {child} has two parent joints")
        org = je.find("origin")
        j = {"name": name, "type": jtype, "parent": parent, "child": child,
             "pos": _xyz(org, "xyz"), "rpy": _xyz(org, "rpy"), "axis": _xyz(je.find("axis"), "xyz", "1 0 0"),
             "limit": None}
        if jtype in ("revolute", "prismatic"):
            lim = je.find("limit")
            if lim is None:
                raise SpecError(f"URDF: {jtype} joint {name} lacks <limit>")
            j["limit"] = (_fattr(lim, "lower", f"joint {name} limit", 0.0), _fattr(lim, "upper", f"joint {name} limit", 0.0))
        elif jtype not in ("fixed", "continuous"):
            raise SpecError(f"URDF: joint {name} has unsupported type {jtype!r}")
        child_of[child] = j
        joints.append(j)
    roots = [n for n in links if n not in child_of]
    if len(roots) != 1:
        raise SpecError(f"URDF: expected exactly one root link, found {roots}")
    return links, joints, roots[0]


# ---------------------------------------------------------------- MJCF generation
def build_mjcf(spec, links, joints, root):
    children = {}
    for j in joints:
        children.setdefault(j["parent"], []).append(j)
    fric = spec["scene"]["friction"]
    lift = spec["cart"]["lift"]
    lines = []
    emit = lines.append

    def subtree_mass(link):
        m = links[link]["inertial"]["mass"] if links[link]["inertial"] else 0.0
        return m + sum(subtree_mass(j["child"]) for j in children.get(link, []))

    def link_body(link, depth, moving, gravcomp):
        ind = "  " * depth
        L = links[link]
        inr = L["inertial"]
        if inr is not None and inr["mass"] > 0:
            I = inr["I"]
            M = [[I["ixx"], I["ixy"], I["ixz"]], [I["ixy"], I["iyy"], I["iyz"]], [I["ixz"], I["iyz"], I["izz"]]]
            if any(abs(a) > 0 for a in inr["rpy"]):  # rotate the tensor into the link frame: R M R^T
                R = rpy_to_mat(*inr["rpy"])
                RM = [[sum(R[i][k] * M[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
                M = [[sum(RM[i][k] * R[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
            full = (M[0][0], M[1][1], M[2][2], M[0][1], M[0][2], M[1][2])
            emit(f'{ind}<inertial pos="{fmt(inr["pos"])}" mass="{inr["mass"]:.9g}" fullinertia="{fmt(full)}"/>')
        elif moving and subtree_mass(link) <= 0:
            emit(f'{ind}<inertial pos="0 0 0" mass="{TINY_MASS}" diaginertia="1e-10 1e-10 1e-10"/>')
        for gi, g in enumerate(L["geoms"]):
            q = rpy_to_quat(*g["rpy"])
            emit(f'{ind}<geom name="{link}_col{gi}" type="{g["type"]}" size="{fmt(g["size"])}" pos="{fmt(g["pos"])}" '
                 f'quat="{fmt(q)}" contype="{ROBOT_CONTYPE}" conaffinity="{ROBOT_CONAFFINITY}" friction="{fric:.9g} 0.005 0.0001"/>')
        for j in children.get(link, []):
            pos = list(j["pos"])
            jtype = j["type"]
            if jtype == "prismatic":
                off = lift if j["name"] == LIFT_JOINT else 0.0
                if j["name"] != LIFT_JOINT:
                    print(f"mujoco_peer: warning: prismatic joint {j['name']} held fixed at 0", file=sys.stderr)
                R = rpy_to_mat(*j["rpy"])
                a = j["axis"]
                n = math.sqrt(sum(x * x for x in a)) or 1.0
                pos = [pos[i] + off * sum(R[i][k] * a[k] for k in range(3)) / n for i in range(3)]
            child = j["child"]
            child_moving = moving or jtype in ("revolute", "continuous")
            child_gc = gravcomp or child == GRAVCOMP_ROOT
            gc = ' gravcomp="1"' if child_gc else ""
            emit(f'{ind}<body name="{child}" pos="{fmt(pos)}" quat="{fmt(rpy_to_quat(*j["rpy"]))}"{gc}>')
            if jtype in ("revolute", "continuous"):
                rng = ""
                if jtype == "revolute":
                    rng = f' range="{j["limit"][0]:.9g} {j["limit"][1]:.9g}" limited="true"'
                else:
                    rng = ' limited="false"'
                emit(f'{ind}  <joint name="{j["name"]}" type="hinge" axis="{fmt(j["axis"])}"{rng} damping="0" armature="0"/>')
            link_body(child, depth + 1, child_moving, child_gc)
            emit(f"{ind}</body>")

    c = spec["cart"]
    emit('<mujoco model="mujoco_peer">')
    emit('  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>')
    emit(f'  <option timestep="{spec["dt"]:.9g}" integrator="implicitfast" gravity="0 0 -9.81"/>')
    emit("  <worldbody>")
    emit(f'    <geom name="floor" type="plane" size="0 0 0.05" contype="{ENV_CONTYPE}" conaffinity="{ENV_CONAFFINITY}" '
         f'friction="{fric:.9g} 0.005 0.0001"/>')
    t = spec["scene"]["table"]
    if t is not None:
        emit(f'    <geom name="table" type="box" pos="{fmt(t["center"])}" size="{fmt(t["half_extents"])}" '
             f'contype="{ENV_CONTYPE}" conaffinity="{ENV_CONAFFINITY}" friction="{fric:.9g} 0.005 0.0001"/>')
    for i, o in enumerate(spec["scene"]["objects"]):
        m, r, hh = o["mass"], o["radius"], o["half_height"]
        ixx = m * (3 * r * r + 4 * hh * hh) / 12
        izz = m * r * r / 2
        emit(f'    <body name="obj{i}_{_safe(o["name"])}" pos="{fmt(o["pos"])}">')
        emit("      <freejoint/>")
        emit(f'      <inertial pos="0 0 0" mass="{m:.9g}" diaginertia="{ixx:.9g} {ixx:.9g} {izz:.9g}"/>')
        emit(f'      <geom type="cylinder" size="{r:.9g} {hh:.9g}" contype="{ENV_CONTYPE}" conaffinity="{ENV_CONAFFINITY}" '
             f'friction="{fric:.9g} 0.005 0.0001"/>')
        emit("    </body>")
    gc = ' gravcomp="1"' if root == GRAVCOMP_ROOT else ""
    emit(f'    <body name="{root}" pos="{c["x"]:.9g} {c["y"]:.9g} 0" quat="{fmt(rpy_to_quat(0, 0, c["yaw"]))}"{gc}>')
    link_body(root, 3, False, root == GRAVCOMP_ROOT)
    emit("    </body>")
    emit("  </worldbody>")
    emit("  <actuator>")
    for j in spec["joints"]:
        emit(f'    <position name="act_{j["name"]}" joint="{j["name"]}" kp="{j["kp"]:.9g}" kv="{j["kd"]:.9g}" '
             f'ctrllimited="false" forcelimited="true" forcerange="{-j["effort"]:.9g} {j["effort"]:.9g}"/>')
    emit("  </actuator>")
    emit("</mujoco>")
    return "\n".join(lines) + "\n"


def _safe(s):
    return "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in str(s))


def check_joints(spec, joints):
    by_name = {j["name"]: j for j in joints}
    for j in spec["joints"]:
        uj = by_name.get(j["name"])
        if uj is None:
            raise SpecError(f"spec joint {j['name']!r} is not a joint of the URDF {spec['urdf']}")
        if uj["type"] not in ("revolute", "continuous"):
            raise SpecError(f"spec joint {j['name']!r} is a {uj['type']} joint in the URDF; only revolute joints can be actuated")


# ---------------------------------------------------------------- reference trajectory
def reference(spec, np):
    """-> (t after each step [N], ref [N, nj], ctrl [N, nj]) following the contract in the docstring."""
    dt, cdt = spec["dt"], spec["control_dt"]
    steps = int(round(spec["seconds"] / dt))
    q0 = np.array([j["q0"] for j in spec["joints"]])
    kp = np.array([j["kp"] for j in spec["joints"]])
    kd = np.array([j["kd"] for j in spec["joints"]])
    tg = np.array(spec["targets"], dtype=float)
    prev_rows = np.vstack([q0[None, :], tg[:-1]])
    t = (np.arange(steps) + 1) * dt
    k = np.floor(t / cdt + 1e-9).astype(np.int64)
    k = np.minimum(k, len(tg) - 1)
    s = (t - k * cdt) / cdt
    prev, tgt = prev_rows[k], tg[k]
    beyond = t >= len(tg) * cdt * (1 - 1e-12)  # past the last tick: hold the last row
    s = np.where(beyond, 1.0, s)
    ref = prev + (tgt - prev) * s[:, None]
    vref = np.where(beyond[:, None], 0.0, (tgt - prev) / cdt)
    ctrl = ref + (kd / kp)[None, :] * vref
    return t, ref, ctrl


# ---------------------------------------------------------------- main
def emit_result(obj, out_path):
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    obj = {k: clean(v) for k, v in obj.items()}
    text = json.dumps(obj)
    print(text)
    if out_path:
        with open(out_path, "w") as fh:
            fh.write(text + "\n")


def run(spec, out_path, dump_xml=None):
    links, joints, root = load_urdf(spec["urdf"])
    check_joints(spec, joints)
    xml = build_mjcf(spec, links, joints, root)
    if dump_xml:
        with open(dump_xml, "w") as fh:
            fh.write(xml)

    try:
        import numpy as np
        import mujoco
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        emit_result({"available": False, "reason": f"import failed: {type(e).__name__}: {e}"}, out_path)
        return 0

    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except Exception as e:  # noqa: BLE001
        raise SpecError(f"MuJoCo rejected the model built from {spec['urdf']}: {e}")
    data = mujoco.MjData(model)

    names = [j["name"] for j in spec["joints"]]
    qadr = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in names])
    act_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_" + n) for n in names]
    assert act_ids == list(range(model.nu)), "actuators must be in spec.joints order"
    q0 = np.array([j["q0"] for j in spec["joints"]])

    t, ref, ctrl = reference(spec, np)
    steps = len(t)

    def reset():
        mujoco.mj_resetData(model, data)
        data.qpos[qadr] = q0
        data.qvel[:] = 0
        data.ctrl[:] = ctrl[0] if steps else q0
        mujoco.mj_forward(model, data)

    # (2) plain Python loop; records qpos of the listed joints and ncon for every step.
    reset()
    qhist = np.empty((steps, len(names)))
    ncon = np.empty(steps, dtype=np.int64)
    step, dctrl, dqpos = mujoco.mj_step, data.ctrl, data.qpos
    t0 = time.perf_counter()
    for i in range(steps):
        dctrl[:] = ctrl[i]
        step(model, data)
        qhist[i] = dqpos[qadr]
        ncon[i] = data.ncon
    loop_s = time.perf_counter() - t0
    loop_rate = steps / loop_s if loop_s > 0 else float("nan")
    for w in range(len(data.warning)):
        if data.warning[w].number:
            print(f"mujoco_peer: MuJoCo warning {mujoco.mjtWarning(w).name}: {data.warning[w].number}x", file=sys.stderr)

    # Tracking error from the Python-loop run.
    err = qhist - ref
    mask = t >= spec["rms_from"] - 1e-12
    tr = [names.index(n) for n in spec["tracked"]]
    e = err[mask][:, tr]
    if e.size:
        rms = float(np.sqrt(np.mean(e * e)))
        per = np.sqrt(np.mean(e * e, axis=0))
        wi = int(np.argmax(np.where(np.isfinite(per), per, np.inf)))
        worst_name, worst = spec["tracked"][wi], float(per[wi])
    else:
        rms, worst_name, worst = float("nan"), None, float("nan")

    # (1) compiled loop: mujoco.rollout, single thread, best of 3.
    rate = loop_rate
    try:
        from mujoco import rollout as mj_rollout
    except ImportError as e:
        mj_rollout = None
        print(f"mujoco_peer: mujoco.rollout unavailable ({e}); mujoco_steps_per_s = Python loop rate", file=sys.stderr)
    if mj_rollout is not None and steps:
        spec_full = mujoco.mjtState.mjSTATE_FULLPHYSICS
        reset()
        init = np.empty(mujoco.mj_stateSize(model, spec_full))
        mujoco.mj_getState(model, data, init, spec_full)
        control = np.ascontiguousarray(ctrl[None, :, :], dtype=np.float64)
        rdata = mujoco.MjData(model)
        best = float("inf")
        state = None
        for _ in range(3):
            t0 = time.perf_counter()
            state, _sens = mj_rollout.rollout(model, rdata, init[None, :], control)
            best = min(best, time.perf_counter() - t0)
        rate = steps / best if best > 0 else float("nan")
        # Cross-check: the rollout's qpos trajectory should match the Python loop.
        qoff = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
        rq = state[0][:, qoff + qadr]
        diff = float(np.nanmax(np.abs(rq - qhist))) if rq.size else 0.0
        if not diff < 1e-6:
            print(f"mujoco_peer: note: rollout and Python loop qpos differ by up to {diff:.3g} rad", file=sys.stderr)

    emit_result({
        "available": True,
        "mujoco_version": mujoco.__version__,
        "dt": spec["dt"],
        "steps": steps,
        "mujoco_steps_per_s": rate,
        "mujoco_python_loop_steps_per_s": loop_rate,
        "realtime_factor": rate * spec["dt"],
        "tracking_rms_rad": rms,
        "tracking_worst_joint": worst_name,
        "tracking_worst_rms_rad": worst,
        "mean_contacts": float(np.mean(ncon)) if steps else 0.0,
        "n_dof": int(model.nv),
    }, out_path)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", required=True, help="spec JSON written by the Rust side")
    ap.add_argument("--out", help="also write the result JSON here")
    ap.add_argument("--dump-xml", help="write the generated MJCF here (debugging)")
    args = ap.parse_args(argv)
    try:
        spec = load_spec(args.spec)
        return run(spec, args.out, args.dump_xml)
    except SpecError as e:
        print(f"mujoco_peer: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
