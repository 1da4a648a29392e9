//! The environment in Rapier: floor, table, static clutter and loose objects, built from a scene
//! instance. Every collider carries a [`SurfaceMaterial`] index in its user data so the sensor can
//! shade and label what it hits.

use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::*;

use crate::scene::{Object, Scene, SceneInstance, Shape};

use super::{GROUP_CART, GROUP_ENV, GROUP_ROBOT};

/// Objects are placed this far above their support so they settle instead of starting in contact.
pub const REST_CLEARANCE: f32 = 0.0005;

/// Collider user data of robot and cart links (they have no scene material).
pub const ROBOT_USER_DATA: u128 = u128::MAX;

/// Appearance of a surface, for rendering and the depth-noise model.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceMaterial {
    /// Name of the scene element ("table", an object's or static's name, "floor").
    pub label: String,
    pub color: [f32; 3],
    pub reflectivity: f32,
}

/// A loose (dynamic) object.
#[derive(Clone, Debug)]
pub struct EnvObject {
    pub name: String,
    pub kind: String,
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
    pub shape: Shape,
}

pub(crate) struct Environment {
    pub objects: Vec<EnvObject>,
    pub materials: Vec<SurfaceMaterial>,
}

/// Pieces of an object's compound collider, in its base frame (z up from the base centre).
pub fn object_pieces(shape: &Shape) -> Vec<(Pose, SharedShape)> {
    let upright =
        |p: Vector| Pose::from_parts(p, Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2));
    let open_vessel = |radius: f32, height: f32, wall: f32, staves: usize| {
        let mut v = vec![(
            upright(Vector::new(0.0, 0.0, wall / 2.0)),
            SharedShape::cylinder(wall / 2.0, radius),
        )];
        let chord = 2.0 * radius * (std::f32::consts::PI / staves as f32).tan();
        let h = height - wall;
        for k in 0..staves {
            let a = k as f32 * std::f32::consts::TAU / staves as f32;
            let r = radius - wall / 2.0;
            let pose = Pose::from_parts(
                Vector::new(r * a.cos(), r * a.sin(), wall + h / 2.0),
                Rotation::from_rotation_z(a),
            );
            v.push((pose, SharedShape::cuboid(wall / 2.0, chord / 2.0, h / 2.0)));
        }
        v
    };
    match *shape {
        Shape::Cup {
            radius,
            height,
            wall,
        } => open_vessel(radius as f32, height as f32, wall as f32, 12),
        Shape::Bowl {
            radius,
            height,
            wall,
        } => open_vessel(radius as f32, height as f32, wall as f32, 20),
        Shape::Mug {
            radius,
            height,
            wall,
        } => {
            let (r, h, w) = (radius as f32, height as f32, wall as f32);
            let mut v = open_vessel(r, h, w, 12);
            let t = 0.006;
            let reach = 0.6 * r;
            v.push((
                Pose::from_translation(Vector::new(r + reach / 2.0, 0.0, 0.75 * h)),
                SharedShape::cuboid(reach / 2.0, t, t),
            ));
            v.push((
                Pose::from_translation(Vector::new(r + reach / 2.0, 0.0, 0.3 * h)),
                SharedShape::cuboid(reach / 2.0, t, t),
            ));
            v.push((
                Pose::from_translation(Vector::new(r + reach, 0.0, 0.525 * h)),
                SharedShape::cuboid(t, t, 0.225 * h + t),
            ));
            v
        }
        Shape::Bottle {
            radius,
            height,
            neck_radius,
            neck_height,
        } => {
            let (r, h, nr, nh) = (
                radius as f32,
                height as f32,
                neck_radius as f32,
                neck_height as f32,
            );
            vec![
                (
                    upright(Vector::new(0.0, 0.0, h / 2.0)),
                    SharedShape::cylinder(h / 2.0, r),
                ),
                (
                    upright(Vector::new(0.0, 0.0, h + nh / 2.0)),
                    SharedShape::cylinder(nh / 2.0, nr),
                ),
            ]
        }
        Shape::Ball { radius } => vec![(
            Pose::from_translation(Vector::new(0.0, 0.0, radius as f32)),
            SharedShape::ball(radius as f32),
        )],
        Shape::Box { size } => vec![(
            Pose::from_translation(Vector::new(0.0, 0.0, size[2] as f32 / 2.0)),
            SharedShape::cuboid(
                size[0] as f32 / 2.0,
                size[1] as f32 / 2.0,
                size[2] as f32 / 2.0,
            ),
        )],
    }
}

impl Environment {
    pub fn build(world: &mut PhysicsWorld, scene: &Scene, instance: &SceneInstance) -> Self {
        let env_groups = env_groups();
        let mut materials = Vec::new();
        let add_static = |world: &mut PhysicsWorld,
                          materials: &mut Vec<SurfaceMaterial>,
                          pose: Pose,
                          half: Vector,
                          friction: f64,
                          mat: SurfaceMaterial| {
            let body = world
                .bodies
                .insert(RigidBodyBuilder::fixed().pose(pose).build());
            let c = ColliderBuilder::cuboid(half.x, half.y, half.z)
                .friction(friction as f32)
                .collision_groups(env_groups)
                .user_data(materials.len() as u128)
                .build();
            materials.push(mat);
            world
                .colliders
                .insert_with_parent(c, body, &mut world.bodies);
        };

        // Floor: a thick slab whose top is z = 0.
        let f = &scene.floor;
        add_static(
            world,
            &mut materials,
            Pose::from_translation(Vector::new(0.0, 0.0, -0.1)),
            Vector::new(10.0, 10.0, 0.1),
            f.friction,
            SurfaceMaterial {
                label: "floor".into(),
                color: f.color,
                reflectivity: f.reflectivity,
            },
        );

        // Table: top plus four legs.
        let t = &scene.table;
        let rot = Rotation::from_rotation_z(t.yaw as f32);
        let centre = Vector::new(t.position[0] as f32, t.position[1] as f32, 0.0);
        let (lx, ly, th, hgt) = (
            t.size[0] as f32,
            t.size[1] as f32,
            t.size[2] as f32,
            t.height as f32,
        );
        let table_mat = SurfaceMaterial {
            label: "table".into(),
            color: t.color,
            reflectivity: t.reflectivity,
        };
        add_static(
            world,
            &mut materials,
            Pose::from_parts(centre + Vector::new(0.0, 0.0, hgt - th / 2.0), rot),
            Vector::new(lx / 2.0, ly / 2.0, th / 2.0),
            t.friction,
            table_mat.clone(),
        );
        let leg = 0.025f32;
        for (sx, sy) in [(-1.0f32, -1.0f32), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
            let local = Vector::new(
                sx * (lx / 2.0 - 2.0 * leg),
                sy * (ly / 2.0 - 2.0 * leg),
                (hgt - th) / 2.0,
            );
            add_static(
                world,
                &mut materials,
                Pose::from_parts(centre + rot * local, rot),
                Vector::new(leg, leg, (hgt - th) / 2.0),
                t.friction,
                SurfaceMaterial {
                    label: "table_leg".into(),
                    ..table_mat.clone()
                },
            );
        }

        for s in &scene.statics {
            let pose = Pose::from_parts(
                Vector::new(
                    s.position[0] as f32,
                    s.position[1] as f32,
                    s.position[2] as f32,
                ),
                Rotation::from_rotation_z(s.yaw as f32),
            );
            let half = Vector::new(s.size[0] as f32, s.size[1] as f32, s.size[2] as f32) * 0.5;
            add_static(
                world,
                &mut materials,
                pose,
                half,
                0.8,
                SurfaceMaterial {
                    label: s.name.clone(),
                    color: s.color,
                    reflectivity: s.reflectivity,
                },
            );
        }

        let mut env = Self {
            objects: Vec::new(),
            materials,
        };
        for (o, (p, yaw)) in scene.objects.iter().zip(&instance.object_poses) {
            let pose = Pose::from_parts(
                Vector::new(p[0] as f32, p[1] as f32, p[2] as f32 + REST_CLEARANCE),
                Rotation::from_rotation_z(*yaw as f32),
            );
            env.add_object(world, o, pose);
        }
        env
    }

    /// Adds a loose object at `pose` (scene objects at build time, task props such as the Pour
    /// task's particles later) and returns its index.
    pub fn add_object(&mut self, world: &mut PhysicsWorld, o: &Object, pose: Pose) -> usize {
        let body = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(pose)
                .ccd_enabled(true)
                .build(),
        );
        let c = ColliderBuilder::compound(object_pieces(&o.shape))
            .mass(o.mass as f32)
            .friction(o.friction as f32)
            .collision_groups(if o.kind == "particle" {
                // Pour's particles never touch the robot: a held cup stops touching the hand, so
                // its fingers close through the cup's wall and would fling what is inside.
                held_groups()
            } else {
                env_groups()
            })
            .user_data(self.materials.len() as u128)
            .build();
        self.materials.push(SurfaceMaterial {
            label: o.name.clone(),
            color: o.color,
            reflectivity: o.reflectivity,
        });
        let collider = world
            .colliders
            .insert_with_parent(c, body, &mut world.bodies);
        self.objects.push(EnvObject {
            name: o.name.clone(),
            kind: o.kind.clone(),
            body,
            collider,
            shape: o.shape.clone(),
        });
        self.objects.len() - 1
    }

    /// Adds a visual-only marker (the Wipe task's dirt): a thin box the sensor sees but nothing
    /// collides with.
    pub fn add_marker(
        &mut self,
        world: &mut PhysicsWorld,
        material: SurfaceMaterial,
        pose: Pose,
        half: Vector,
    ) -> ColliderHandle {
        let c = ColliderBuilder::cuboid(half.x, half.y, half.z)
            .position(pose)
            .sensor(true)
            .collision_groups(InteractionGroups::none())
            .user_data(self.materials.len() as u128)
            .build();
        self.materials.push(material);
        world.colliders.insert(c)
    }
}

/// Collision groups of a held object: the environment, not the robot.
pub(crate) fn held_groups() -> InteractionGroups {
    InteractionGroups::new(GROUP_ENV, GROUP_ENV | GROUP_CART, InteractionTestMode::And)
}

/// Collision groups of environment colliders.
pub(crate) fn env_groups() -> InteractionGroups {
    InteractionGroups::new(
        GROUP_ENV,
        GROUP_ROBOT | GROUP_ENV | GROUP_CART,
        InteractionTestMode::And,
    )
}
