//! The scripted operator (teleop) plus retargeting as a controller: it reads the simulator's ground
//! truth through [`GroundTruth`](crate::hardware::GroundTruth), with the operator's own perception
//! delay, so it runs wherever a simulated backend runs: demonstrations, and evaluation as the
//! positive control (the same scene sampling, safety layer, monitors and episode length as a
//! policy).

use rapier3d::math::{Pose, Vector};

use super::Agent;
use crate::hardware::{Controller, ControllerError, JointState};
use crate::robot::{JointLayout, LinkId, RobotModel, Side};
use crate::sim::task::{self, Task, TaskKind};
use crate::sim::Simulator;
use crate::teleop::operator::{OperatorConfig, Perception, ScriptedOperator};
use crate::teleop::retarget::{RetargetConfig, Retargeter};
use crate::teleop::TeleopError;

/// Sign of the wrist-yaw command that tips a right-hand side grasp toward its palm.
const TWIST_SIGN: f32 = 1.0;

pub struct OperatorController {
    operator: ScriptedOperator,
    retarget: Retargeter,
    state_layout: JointLayout,
    action_layout: JointLayout,
    perception: Option<Perception>,
    q_full: Vec<f32>,
    root: Pose,
    root_link: LinkId,
    /// The head camera: where the operator's eyes are.
    eyes_link: LinkId,
    /// Blind: sight frozen at the first frame (see [`Self::blind`]); the frozen view.
    blind: bool,
    first_sight: Option<(Pose, Vector, Vec<Vector>)>,
}

impl OperatorController {
    /// The operator for one episode on `sim` (its start pose is the operator's home).
    pub fn new(
        sim: &Simulator,
        model: &RobotModel,
        task: TaskKind,
        seed: u64,
        operator: OperatorConfig,
        retarget: RetargetConfig,
    ) -> Result<Self, TeleopError> {
        let retarget = Retargeter::new(model, retarget)?;
        // The operator's home: tool poses at the start pose; its head straight above the waist
        // pivot.
        let q0 = sim.joint_positions().to_vec();
        let root0 = sim.link_pose(model.root);
        let home = [
            retarget.arm(Side::Left).tool_pose(&q0, root0)?,
            retarget.arm(Side::Right).tool_pose(&q0, root0)?,
        ];
        let head_home =
            Pose::from_translation(retarget.upper_body().pivot() + Vector::new(0.0, 0.0, 0.5));
        let operator = ScriptedOperator::new(operator, task, seed, home, head_home)?;
        Ok(Self {
            operator,
            retarget,
            state_layout: JointLayout::state32(model)?,
            action_layout: JointLayout::action25(model)?,
            perception: None,
            q_full: q0,
            root: root0,
            root_link: model.root,
            eyes_link: model.require_link("head_camera_optical_frame")?,
            blind: false,
            first_sight: None,
        })
    }

    /// The same operator with its sight frozen at the first frame it perceives: the object's
    /// pose, the goal and the marks stay as first seen; what it feels (holding) and where its own
    /// hands are stay live, as the blind policy keeps its joint state. The negative control that
    /// needs no trained policy: its successes are what a grasp at a stale place gets. Evaluation
    /// shows it another episode's first frame before the episode starts (see
    /// [`Blind`](super::Blind) for why).
    pub fn blind(mut self) -> Self {
        self.blind = true;
        self
    }

    pub fn is_blind(&self) -> bool {
        self.blind
    }
}

impl Controller for OperatorController {
    fn reset(&mut self, _state: &JointState) {
        self.retarget.reset();
    }

    fn act(
        &mut self,
        _tick: u64,
        time: f64,
        _state: &JointState,
    ) -> Result<Vec<f32>, ControllerError> {
        let p = self
            .perception
            .take()
            .ok_or(ControllerError::Missing("no perception for this tick"))?;
        let human = self.operator.act(p);
        let out = self
            .retarget
            .step(time, &human, &self.q_full, self.root)
            .map_err(ControllerError::failed)?;
        let mut action = out.action;
        let (side, twist) = self.operator.twist();
        if twist != 0.0 {
            let name = format!("{}_wrist_yaw", side.name());
            if let Some(i) = self.action_layout.index_of(&name) {
                let c = &self.action_layout.channels()[i];
                action[i] = (action[i] + TWIST_SIGN * twist).clamp(c.lower, c.upper);
            }
        }
        tracing::trace!(
            time,
            position_error = out.right_ik.position_error,
            rotation_error = out.right_ik.rotation_error,
            "right arm IK"
        );
        // Channels the action does not command (waist yaw and roll, head roll, wrist roll and
        // pitch) are held at zero, as iDP3's deployment does.
        let mut targets = vec![0.0f32; self.state_layout.len()];
        self.action_layout
            .scatter_into(&action, &self.state_layout, &mut targets);
        Ok(targets)
    }
}

impl Agent for OperatorController {
    fn wants_ground_truth(&self) -> bool {
        true
    }

    fn perceive(
        &mut self,
        sim: &Simulator,
        task: Option<&dyn Task>,
    ) -> Result<(), ControllerError> {
        let task = task.ok_or(ControllerError::Missing(
            "the scripted operator needs a task monitor",
        ))?;
        let scene = task.scene(sim);
        let object = scene.object;
        let holder = task::holder(sim, object);
        let mut scene = scene;
        let mut object_pose = sim.object_pose(object);
        if self.blind {
            let (pose, goal, marks) = self
                .first_sight
                .get_or_insert_with(|| (object_pose, scene.goal, scene.marks.clone()))
                .clone();
            object_pose = pose;
            scene.goal = goal;
            scene.marks = marks;
        }
        self.perception = Some(Perception {
            time: sim.time(),
            object: object_pose,
            object_height: sim.objects()[object].shape.height() as f32,
            tool: [sim.grasp_point(Side::Left), sim.grasp_point(Side::Right)],
            holding: [holder == Some(Side::Left), holder == Some(Side::Right)],
            scene,
            eyes: sim.link_pose(self.eyes_link).translation,
        });
        self.q_full = sim.joint_positions().to_vec();
        self.root = sim.link_pose(self.root_link);
        Ok(())
    }
}
