//! Scene files: a typed TOML description of the table, objects, static clutter, the cart pose and
//! lift height (nominal values plus randomisation ranges) and third-person cameras.
//!
//! [`Scene::load`] parses and validates; every error names the file, the field and the value.
//! [`Scene::sample`] draws one concrete [`SceneInstance`] from a seed (cart pose, lift, object poses),
//! which is what the simulator builds.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::util::rng::Rng;

/// The Pick&Place training scene of the paper, embedded so the harness runs with no files.
pub const LAB_SCENE: &str = include_str!("../../scenes/lab.toml");
pub const LAB_SCENE_NAME: &str = "scenes/lab.toml (embedded)";

/// Every scene shipped in `scenes/`, embedded by name, so experiment files and commands can name a
/// scene (`kitchen`) and run from any directory with no files.
pub const BUILTIN_SCENES: &[(&str, &str)] = &[
    ("lab", LAB_SCENE),
    ("lab_pour", include_str!("../../scenes/lab_pour.toml")),
    ("lab_wipe", include_str!("../../scenes/lab_wipe.toml")),
    ("lab_mug", include_str!("../../scenes/lab_mug.toml")),
    ("lab_bottle", include_str!("../../scenes/lab_bottle.toml")),
    (
        "lab_new_view",
        include_str!("../../scenes/lab_new_view.toml"),
    ),
    (
        "lab_pour_mug",
        include_str!("../../scenes/lab_pour_mug.toml"),
    ),
    (
        "lab_pour_new_view",
        include_str!("../../scenes/lab_pour_new_view.toml"),
    ),
    ("kitchen", include_str!("../../scenes/kitchen.toml")),
    (
        "kitchen_pour",
        include_str!("../../scenes/kitchen_pour.toml"),
    ),
    ("office", include_str!("../../scenes/office.toml")),
    (
        "meeting_room",
        include_str!("../../scenes/meeting_room.toml"),
    ),
];

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {}: {source}", file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("malformed scene file {file}: {}", source.to_string().trim_end())]
    Parse {
        file: String,
        #[source]
        source: toml::de::Error,
    },
    #[error("invalid scene file {file}: field `{field}` = {value}: {reason}")]
    Invalid {
        file: String,
        field: String,
        value: String,
        reason: String,
    },
}

/// A closed interval `[lo, hi]` used for randomisation; `[x, x]` disables it.
pub type Range = [f64; 2];

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// URDF path relative to the scene file; absent means the embedded GR1T2 cart robot.
    #[serde(default)]
    pub robot: Option<PathBuf>,
    pub cart: Cart,
    pub table: Table,
    #[serde(default)]
    pub objects: Vec<Object>,
    #[serde(default, rename = "static")]
    pub statics: Vec<StaticBox>,
    #[serde(default)]
    pub cameras: Vec<CameraPose>,
    #[serde(default)]
    pub floor: Floor,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Cart {
    /// Nominal cart position on the floor (m) and heading (rad).
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub yaw: f64,
    /// Pelvis height above the floor (m), set by the cart's lift joint.
    pub lift: f64,
    /// Allowed lift range of this cart (m). Default 0.70-1.30: no public figure exists; it covers
    /// seated-to-standing table work (reference section 5).
    #[serde(default = "default_lift_range")]
    pub lift_range: Range,
    /// Randomisation added to the nominal pose per episode.
    #[serde(default)]
    pub randomize: CartRandomize,
}

fn default_lift_range() -> Range {
    [0.70, 1.30]
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CartRandomize {
    #[serde(default)]
    pub x: Range,
    #[serde(default)]
    pub y: Range,
    #[serde(default)]
    pub yaw: Range,
    #[serde(default)]
    pub lift: Range,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Table {
    /// Centre of the table top in the floor plane (m).
    pub position: [f64; 2],
    #[serde(default)]
    pub yaw: f64,
    /// Top length (x), width (y) and thickness (m).
    pub size: [f64; 3],
    /// Height of the top surface above the floor (m).
    pub height: f64,
    #[serde(default = "default_friction")]
    pub friction: f64,
    pub color: [f32; 3],
    /// Diffuse reflectivity in [0, 1] for the depth sensor's noise model.
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f32,
}

fn default_friction() -> f64 {
    0.8
}

fn default_reflectivity() -> f32 {
    0.6
}

/// The geometry of a movable object. Dimensions in metres; shapes stand upright on their base.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Shape {
    /// An open cup: a base disc and a wall of `segments` staves.
    Cup {
        radius: f64,
        height: f64,
        #[serde(default = "default_wall")]
        wall: f64,
    },
    /// A mug: a cup with a handle on its +x side.
    Mug {
        radius: f64,
        height: f64,
        #[serde(default = "default_wall")]
        wall: f64,
    },
    /// A bottle: a body cylinder and a narrower neck.
    Bottle {
        radius: f64,
        height: f64,
        neck_radius: f64,
        neck_height: f64,
    },
    /// An open bowl (a shallow cup).
    Bowl {
        radius: f64,
        height: f64,
        #[serde(default = "default_wall")]
        wall: f64,
    },
    /// A box, e.g. a sponge: full sizes x, y, z.
    Box { size: [f64; 3] },
    /// A ball, e.g. one of the Pour task's particles.
    Ball { radius: f64 },
}

fn default_wall() -> f64 {
    0.004
}

impl Shape {
    /// Height of the object standing upright.
    pub fn height(&self) -> f64 {
        match self {
            Shape::Cup { height, .. } | Shape::Mug { height, .. } | Shape::Bowl { height, .. } => {
                *height
            }
            Shape::Bottle {
                height,
                neck_height,
                ..
            } => height + neck_height,
            Shape::Box { size } => size[2],
            Shape::Ball { radius } => 2.0 * radius,
        }
    }

    /// Radius of the object's footprint circle.
    pub fn footprint_radius(&self) -> f64 {
        match self {
            Shape::Cup { radius, .. }
            | Shape::Bowl { radius, .. }
            | Shape::Bottle { radius, .. } => *radius,
            Shape::Mug { radius, .. } => radius * 1.6,
            Shape::Box { size } => 0.5 * (size[0] * size[0] + size[1] * size[1]).sqrt(),
            Shape::Ball { radius } => *radius,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Object {
    pub name: String,
    /// What the object is for the task monitors: cup, mug, bottle, bowl, sponge, box.
    pub kind: String,
    pub shape: Shape,
    pub mass: f64,
    #[serde(default = "default_friction")]
    pub friction: f64,
    pub color: [f32; 3],
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f32,
    pub spawn: Spawn,
}

/// Where an object appears: uniformly in an axis-aligned rectangle of the floor plane, standing on
/// the table (or at `z` when given), with a yaw in `yaw`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Spawn {
    pub center: [f64; 2],
    #[serde(default)]
    pub size: [f64; 2],
    #[serde(default)]
    pub yaw: Range,
    /// Height of the object's base above the floor; default: resting on the table top.
    #[serde(default)]
    pub z: Option<f64>,
}

/// Static clutter and background: walls, shelves, boxes.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StaticBox {
    pub name: String,
    /// Full sizes x, y, z (m).
    pub size: [f64; 3],
    /// Centre (m).
    pub position: [f64; 3],
    #[serde(default)]
    pub yaw: f64,
    pub color: [f32; 3],
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraPose {
    pub name: String,
    pub position: [f64; 3],
    pub look_at: [f64; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Floor {
    pub color: [f32; 3],
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f32,
    #[serde(default = "default_friction")]
    pub friction: f64,
}

impl Default for Floor {
    fn default() -> Self {
        Self {
            color: [0.45, 0.45, 0.47],
            reflectivity: 0.5,
            friction: 0.8,
        }
    }
}

/// One concrete draw of a scene: everything the simulator needs to build the world.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneInstance {
    pub cart_x: f64,
    pub cart_y: f64,
    pub cart_yaw: f64,
    pub lift: f64,
    /// Per object: base centre (x, y, z) and yaw.
    pub object_poses: Vec<([f64; 3], f64)>,
}

impl Scene {
    /// The robot this scene puts on the cart: its `robot` URDF, or the embedded GR1T2 cart robot.
    /// Every command that builds a simulator from a scene takes the model from here.
    pub fn robot_model(&self) -> Result<crate::robot::RobotModel, crate::robot::RobotError> {
        match &self.robot {
            Some(urdf) => crate::robot::RobotModel::from_file(urdf),
            None => crate::robot::RobotModel::default_gr1(),
        }
    }

    /// The embedded lab scene.
    pub fn lab() -> Self {
        Self::parse(LAB_SCENE, LAB_SCENE_NAME).expect("the embedded lab scene is valid")
    }

    /// A shipped scene by name (see [`BUILTIN_SCENES`]); `None` for an unknown name.
    pub fn builtin(name: &str) -> Option<Result<Self, SceneError>> {
        BUILTIN_SCENES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(n, text)| Self::parse(text, &format!("scenes/{n}.toml (embedded)")))
    }

    /// A scene named by a shipped name (`kitchen`) or a file path (anything with a `/` or ending in
    /// `.toml`), relative paths resolved against `base`.
    pub fn resolve(reference: &str, base: &Path) -> Result<Self, SceneError> {
        let is_path = reference.contains('/') || reference.ends_with(".toml");
        match Self::builtin(reference) {
            Some(scene) if !is_path => scene,
            _ if is_path => Self::load(&base.join(reference)),
            _ => Err(SceneError::Invalid {
                file: reference.to_string(),
                field: "scene".into(),
                value: format!("'{reference}'"),
                reason: format!(
                    "neither a file path nor a shipped scene ({})",
                    BUILTIN_SCENES
                        .iter()
                        .map(|(n, _)| *n)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }),
        }
    }

    /// Reads and validates a scene file.
    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        let mut scene = Self::parse(&text, &path.display().to_string())?;
        if let Some(robot) = &scene.robot {
            if robot.is_relative() {
                scene.robot = Some(path.parent().unwrap_or(Path::new(".")).join(robot));
            }
        }
        Ok(scene)
    }

    /// Parses and validates scene text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Self, SceneError> {
        let scene: Scene = toml::from_str(text).map_err(|e| SceneError::Parse {
            file: file.to_string(),
            source: e,
        })?;
        scene.validate(file)?;
        Ok(scene)
    }

    /// Height of the table top surface.
    pub fn table_top(&self) -> f64 {
        self.table.height
    }

    /// Whether the floor-plane point (x, y) lies on the table top, `margin` inside its edge.
    pub fn on_table(&self, x: f64, y: f64, margin: f64) -> bool {
        let (c, s) = (self.table.yaw.cos(), self.table.yaw.sin());
        let (dx, dy) = (x - self.table.position[0], y - self.table.position[1]);
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        lx.abs() <= self.table.size[0] / 2.0 - margin
            && ly.abs() <= self.table.size[1] / 2.0 - margin
    }

    fn validate(&self, file: &str) -> Result<(), SceneError> {
        let bad = |field: String, value: String, reason: &str| {
            Err(SceneError::Invalid {
                file: file.to_string(),
                field,
                value,
                reason: reason.to_string(),
            })
        };
        let finite = |field: &str, v: f64| -> Result<(), SceneError> {
            if v.is_finite() {
                Ok(())
            } else {
                bad(field.to_string(), v.to_string(), "must be a finite number")
            }
        };
        let positive = |field: String, v: f64| -> Result<(), SceneError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                bad(field, v.to_string(), "must be positive")
            }
        };
        let range = |field: String, r: Range| -> Result<(), SceneError> {
            if r[0].is_finite() && r[1].is_finite() && r[0] <= r[1] {
                Ok(())
            } else {
                bad(
                    field,
                    format!("{r:?}"),
                    "must be [low, high] with low <= high",
                )
            }
        };
        let color = |field: String, c: [f32; 3]| -> Result<(), SceneError> {
            if c.iter().all(|x| (0.0..=1.0).contains(x)) {
                Ok(())
            } else {
                bad(
                    field,
                    format!("{c:?}"),
                    "colour components must lie in [0, 1]",
                )
            }
        };
        let unit = |field: String, v: f32| -> Result<(), SceneError> {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                bad(field, v.to_string(), "must lie in [0, 1]")
            }
        };
        let friction = |field: String, v: f64| -> Result<(), SceneError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                bad(field, v.to_string(), "must be zero or positive")
            }
        };

        if self.name.trim().is_empty() {
            return bad("name".into(), "\"\"".into(), "must not be empty");
        }
        let c = &self.cart;
        finite("cart.x", c.x)?;
        finite("cart.y", c.y)?;
        finite("cart.yaw", c.yaw)?;
        range("cart.lift_range".into(), c.lift_range)?;
        if !(c.lift >= c.lift_range[0] && c.lift <= c.lift_range[1]) {
            return bad(
                "cart.lift".into(),
                c.lift.to_string(),
                &format!("must lie in cart.lift_range {:?}", c.lift_range),
            );
        }
        for (n, r) in [
            ("x", c.randomize.x),
            ("y", c.randomize.y),
            ("yaw", c.randomize.yaw),
            ("lift", c.randomize.lift),
        ] {
            range(format!("cart.randomize.{n}"), r)?;
        }
        if c.lift + c.randomize.lift[0] < c.lift_range[0]
            || c.lift + c.randomize.lift[1] > c.lift_range[1]
        {
            return bad(
                "cart.randomize.lift".into(),
                format!("{:?}", c.randomize.lift),
                "takes the lift outside cart.lift_range",
            );
        }

        let t = &self.table;
        finite("table.position[0]", t.position[0])?;
        finite("table.position[1]", t.position[1])?;
        for (i, s) in t.size.iter().enumerate() {
            positive(format!("table.size[{i}]"), *s)?;
        }
        positive("table.height".into(), t.height)?;
        if t.size[2] >= t.height {
            return bad(
                "table.size[2]".into(),
                t.size[2].to_string(),
                "the top is thicker than the table is high",
            );
        }
        friction("table.friction".into(), t.friction)?;
        color("table.color".into(), t.color)?;
        unit("table.reflectivity".into(), t.reflectivity)?;

        let mut names = std::collections::HashSet::new();
        for (i, o) in self.objects.iter().enumerate() {
            let f = |field: &str| format!("objects[{i}].{field}");
            if !names.insert(o.name.clone()) {
                return bad(
                    f("name"),
                    format!("{:?}", o.name),
                    "two objects share this name",
                );
            }
            positive(f("mass"), o.mass)?;
            friction(f("friction"), o.friction)?;
            color(f("color"), o.color)?;
            unit(f("reflectivity"), o.reflectivity)?;
            match &o.shape {
                Shape::Cup {
                    radius,
                    height,
                    wall,
                }
                | Shape::Mug {
                    radius,
                    height,
                    wall,
                }
                | Shape::Bowl {
                    radius,
                    height,
                    wall,
                } => {
                    positive(f("shape.radius"), *radius)?;
                    positive(f("shape.height"), *height)?;
                    positive(f("shape.wall"), *wall)?;
                    if *wall * 2.0 >= *radius {
                        return bad(
                            f("shape.wall"),
                            wall.to_string(),
                            "the wall is thicker than the radius allows",
                        );
                    }
                }
                Shape::Bottle {
                    radius,
                    height,
                    neck_radius,
                    neck_height,
                } => {
                    positive(f("shape.radius"), *radius)?;
                    positive(f("shape.height"), *height)?;
                    positive(f("shape.neck_radius"), *neck_radius)?;
                    positive(f("shape.neck_height"), *neck_height)?;
                    if neck_radius > radius {
                        return bad(
                            f("shape.neck_radius"),
                            neck_radius.to_string(),
                            "the neck is wider than the body",
                        );
                    }
                }
                Shape::Box { size } => {
                    for (k, s) in size.iter().enumerate() {
                        positive(f(&format!("shape.size[{k}]")), *s)?;
                    }
                }
                Shape::Ball { radius } => positive(f("shape.radius"), *radius)?,
            }
            let s = &o.spawn;
            finite(&f("spawn.center[0]"), s.center[0])?;
            finite(&f("spawn.center[1]"), s.center[1])?;
            for k in 0..2 {
                if !(s.size[k].is_finite() && s.size[k] >= 0.0) {
                    return bad(
                        f(&format!("spawn.size[{k}]")),
                        s.size[k].to_string(),
                        "must be zero or positive",
                    );
                }
            }
            range(f("spawn.yaw"), s.yaw)?;
            let r = o.shape.footprint_radius();
            let corners = [(-0.5, -0.5), (-0.5, 0.5), (0.5, -0.5), (0.5, 0.5)];
            let on_table = corners.iter().all(|(a, b)| {
                self.on_table(s.center[0] + a * s.size[0], s.center[1] + b * s.size[1], r)
            });
            let under_table = corners.iter().any(|(a, b)| {
                self.on_table(s.center[0] + a * s.size[0], s.center[1] + b * s.size[1], -r)
            });
            match s.z {
                None if !on_table => {
                    return bad(
                        f("spawn.center"),
                        format!("{:?} (size {:?})", s.center, s.size),
                        "the spawn region does not lie on the table top (give spawn.z to place the object elsewhere)",
                    )
                }
                Some(z) => {
                    finite(&f("spawn.z"), z)?;
                    let top = self.table_top();
                    let bottom = top - t.size[2];
                    if under_table && z < top && z + o.shape.height() > bottom {
                        return bad(f("spawn.z"), z.to_string(), &format!("the object would be inside the table (its top spans {bottom:.3}-{top:.3} m)"));
                    }
                    if z < 0.0 {
                        return bad(f("spawn.z"), z.to_string(), "the object would be below the floor");
                    }
                }
                None => {}
            }
        }
        for (i, b) in self.statics.iter().enumerate() {
            let f = |field: &str| format!("static[{i}].{field}");
            for (k, s) in b.size.iter().enumerate() {
                positive(f(&format!("size[{k}]")), *s)?;
            }
            for (k, p) in b.position.iter().enumerate() {
                finite(&f(&format!("position[{k}]")), *p)?;
            }
            color(f("color"), b.color)?;
            unit(f("reflectivity"), b.reflectivity)?;
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            let d: f64 = (0..3)
                .map(|k| (cam.look_at[k] - cam.position[k]).powi(2))
                .sum::<f64>()
                .sqrt();
            if !(d > 1e-6) {
                return bad(
                    format!("cameras[{i}].look_at"),
                    format!("{:?}", cam.look_at),
                    "must differ from the camera position",
                );
            }
        }
        color("floor.color".into(), self.floor.color)?;
        friction("floor.friction".into(), self.floor.friction)?;
        Ok(())
    }

    /// Draws one concrete instance. The same seed always gives the same instance.
    pub fn sample(&self, seed: u64) -> SceneInstance {
        let mut rng = Rng::derive(seed, "scene");
        let r = &self.cart.randomize;
        let cart_x = self.cart.x + rng.range(r.x[0], r.x[1]);
        let cart_y = self.cart.y + rng.range(r.y[0], r.y[1]);
        let cart_yaw = self.cart.yaw + rng.range(r.yaw[0], r.yaw[1]);
        let lift = self.cart.lift + rng.range(r.lift[0], r.lift[1]);
        let object_poses = self
            .objects
            .iter()
            .map(|o| self.sample_object_pose(o, &mut rng))
            .collect();
        SceneInstance {
            cart_x,
            cart_y,
            cart_yaw,
            lift,
            object_poses,
        }
    }

    /// A fresh pose for one object inside its spawn region (used at reset and on respawn).
    pub fn sample_object_pose(&self, o: &Object, rng: &mut Rng) -> ([f64; 3], f64) {
        let s = &o.spawn;
        let x = s.center[0] + rng.range(-0.5, 0.5) * s.size[0];
        let y = s.center[1] + rng.range(-0.5, 0.5) * s.size[1];
        let yaw = rng.range(s.yaw[0], s.yaw[1]);
        let z = s.z.unwrap_or(self.table_top());
        ([x, y, z], yaw)
    }

    /// The nominal (un-randomised) instance.
    pub fn nominal(&self) -> SceneInstance {
        SceneInstance {
            cart_x: self.cart.x,
            cart_y: self.cart.y,
            cart_yaw: self.cart.yaw,
            lift: self.cart.lift,
            object_poses: self
                .objects
                .iter()
                .map(|o| {
                    (
                        [
                            o.spawn.center[0],
                            o.spawn.center[1],
                            o.spawn.z.unwrap_or(self.table_top()),
                        ],
                        (o.spawn.yaw[0] + o.spawn.yaw[1]) / 2.0,
                    )
                })
                .collect(),
        }
    }
}
