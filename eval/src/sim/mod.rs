//! The built-in simulator: a deterministic bimanual tabletop with two tasks mirroring ALOHA's.
//!
//! Two arms face each other across a table (left arm on −x, right arm on +x). Each is an end effector
//! `(x, y, z)` plus a gripper opening `g` (1 open, 0 closed), driven by position targets: every step the
//! effector moves toward its target at up to [`MAX_SPEED`], the gripper at up to [`GRIPPER_SPEED`]. A gripper
//! grasps an object when it closes (crosses [`GRASP_THRESHOLD`]) with the object inside its grasp zone; the
//! object then keeps its offset to the effector, so an off-centre grasp stays off-centre and the later stages
//! must compensate for it. Released objects fall back to the table.
//!
//! - `transfer-cube`: the right arm picks the cube and hands it to the left arm. Reward: 1 right gripper
//!   holds the cube, 2 and lifted it, 3 left gripper holds it, 4 left holds it alone, off the table.
//! - `insertion`: the left arm grasps the socket, the right arm the peg, both lift, they meet and the peg
//!   goes into the socket's hole. The hole leaves 6 mm of play per side: a peg misaligned by more is
//!   stopped at the socket's face. Reward: 1 both grasped, 2 both lifted, 3 peg touches the socket,
//!   4 peg inserted 2 cm deep.
//!
//! Success is reaching reward 4 during the episode. Observations: the arms' state (8 values), the object
//! state (8: object A and B positions, and the task as a one-hot that stands in for the instruction, so one
//! policy can learn both tasks) and, optionally, a rendered top-camera image.

mod expert;
mod render;

pub use expert::Expert;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Values per arm in state and action: x, y, z, gripper opening.
pub const ARM_DIM: usize = 4;
/// Both arms: `[left x, y, z, g, right x, y, z, g]`.
pub const STATE_DIM: usize = 2 * ARM_DIM;
pub const ACTION_DIM: usize = STATE_DIM;
/// Object A position, object B position (zeros when the task has one object), task one-hot.
pub const ENV_STATE_DIM: usize = 8;
/// Control rate, as ALOHA.
pub const FPS: f64 = 50.0;
/// Effector speed limit per step (0.8 m/s).
pub const MAX_SPEED: f64 = 0.016;
/// Gripper opening change limit per step.
pub const GRIPPER_SPEED: f64 = 0.2;
/// A gripper below this opening is closed.
pub const GRASP_THRESHOLD: f64 = 0.4;
/// Below this height an object's bottom touches the table.
const TABLE_CONTACT: f64 = 0.002;
/// Released objects fall this far per step.
const FALL_PER_STEP: f64 = 0.02;
const WORKSPACE_MIN: [f64; 3] = [-0.5, -0.35, 0.0];
const WORKSPACE_MAX: [f64; 3] = [0.5, 0.35, 0.4];
pub const LEFT: usize = 0;
pub const RIGHT: usize = 1;

/// Socket geometry: a box with a square hole along x opening toward +x (toward the right arm).
pub const SOCKET_HALF: [f64; 3] = [0.04, 0.03, 0.03];
pub const HOLE_HALF_WIDTH: f64 = 0.016;
pub const HOLE_DEPTH: f64 = 0.06;
/// Peg geometry: a bar along x whose tip (−x end) goes into the hole.
pub const PEG_HALF: [f64; 3] = [0.05, 0.01, 0.01];
/// Insertion depth that counts as inserted.
pub const INSERTED_DEPTH: f64 = 0.02;
pub const CUBE_HALF: [f64; 3] = [0.02, 0.02, 0.02];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Task {
    TransferCube,
    Insertion,
}

impl Task {
    pub const ALL: [Task; 2] = [Task::TransferCube, Task::Insertion];

    pub fn name(self) -> &'static str {
        match self {
            Task::TransferCube => "transfer-cube",
            Task::Insertion => "insertion",
        }
    }

    /// The instruction stored with every demonstration.
    pub fn instruction(self) -> &'static str {
        match self {
            Task::TransferCube => "pick up the cube with the right arm and hand it over to the left arm",
            Task::Insertion => "grasp the peg and the socket, lift them and insert the peg into the socket",
        }
    }

    /// Control steps per episode (the expert needs about 150).
    pub fn episode_len(self) -> usize {
        match self {
            Task::TransferCube => 180,
            Task::Insertion => 180,
        }
    }

    pub fn from_name(name: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Tasks named by an environment spec: `builtin:transfer-cube`, `builtin:insertion`, `builtin:all`
    /// or a comma-separated list (`builtin:transfer-cube,insertion` or `builtin:transfer-cube,builtin:insertion`).
    pub fn parse_env(spec: &str) -> Result<Vec<Task>, String> {
        if !spec.starts_with("builtin:") {
            return Err(format!("environment '{spec}' is not built in: use builtin:transfer-cube, builtin:insertion or builtin:all"));
        }
        // A comma-separated list, each entry with its `builtin:` or not (`builtin:transfer-cube,insertion`).
        let mut tasks = Vec::new();
        for entry in spec.split(',').map(str::trim).filter(|e| !e.is_empty()) {
            let name = entry.strip_prefix("builtin:").unwrap_or(entry);
            let named = match name {
                "all" => Task::ALL.to_vec(),
                _ => vec![Task::from_name(name)
                    .ok_or_else(|| format!("unknown built-in task '{name}' (have: {}, or all)", Task::ALL.map(|t| t.name()).join(", ")))?],
            };
            for task in named {
                if !tasks.contains(&task) {
                    tasks.push(task);
                }
            }
        }
        if tasks.is_empty() {
            return Err(format!("environment '{spec}' names no task"));
        }
        Ok(tasks)
    }
}

/// A rigid box on the table or in a gripper.
#[derive(Debug, Clone)]
pub struct Body {
    pub pos: [f64; 3],
    pub half: [f64; 3],
    /// Per arm: the object's offset from the effector while that arm holds it.
    held: [Option<[f64; 3]>; 2],
    /// The arm the object follows: the first of its holders to have grasped it.
    leader: Option<usize>,
    /// Half extents of the region around the centre where an effector can grasp it.
    grasp_zone: [f64; 3],
    pub color: [u8; 3],
}

impl Body {
    fn new(pos: [f64; 3], half: [f64; 3], grasp_zone: [f64; 3], color: [u8; 3]) -> Self {
        Self { pos, half, held: [None; 2], leader: None, grasp_zone, color }
    }

    pub fn held_by(&self, arm: usize) -> bool {
        self.held[arm].is_some()
    }

    pub fn on_table(&self) -> bool {
        self.pos[2] - self.half[2] <= TABLE_CONTACT
    }

    fn in_grasp_zone(&self, ee: &[f64; 3]) -> bool {
        (0..3).all(|i| (ee[i] - self.pos[i]).abs() <= self.grasp_zone[i])
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Arm {
    pub pos: [f64; 3],
    /// Gripper opening: 1 open, 0 closed.
    pub grip: f64,
}

/// What a policy sees.
#[derive(Debug, Clone)]
pub struct Observation {
    pub state: [f32; STATE_DIM],
    pub env_state: [f32; ENV_STATE_DIM],
    /// Top camera, CHW RGB, when rendering is on.
    pub image: Option<Vec<u8>>,
}

/// One environment instance.
#[derive(Debug, Clone)]
pub struct Env {
    task: Task,
    pub arms: [Arm; 2],
    /// Transfer-cube: `[cube]`; insertion: `[peg, socket]`.
    pub bodies: Vec<Body>,
    image_size: Option<(usize, usize)>,
    max_reward: u8,
}

/// The arms' starting pose: above the table on their own side, open.
const HOME: [[f64; 3]; 2] = [[-0.30, 0.0, 0.20], [0.30, 0.0, 0.20]];

fn uniform(rng: &mut StdRng, lo: f64, hi: f64) -> f64 {
    rng.random_range(lo..hi)
}

impl Env {
    /// A fresh episode with object poses drawn from `seed`; renders `(height, width)` images when given.
    pub fn new(task: Task, seed: u64, image_size: Option<(usize, usize)>) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5e_ed0f_e417);
        let bodies = match task {
            Task::TransferCube => {
                let pos = [uniform(&mut rng, 0.05, 0.25), uniform(&mut rng, -0.15, 0.15), CUBE_HALF[2]];
                vec![Body::new(pos, CUBE_HALF, [0.02, 0.02, 0.015], [220, 40, 40])]
            }
            Task::Insertion => {
                let peg = [uniform(&mut rng, 0.10, 0.25), uniform(&mut rng, -0.15, 0.15), PEG_HALF[2]];
                let socket = [uniform(&mut rng, -0.25, -0.10), uniform(&mut rng, -0.15, 0.15), SOCKET_HALF[2]];
                vec![
                    Body::new(peg, PEG_HALF, [0.03, 0.015, 0.012], [230, 120, 30]),
                    Body::new(socket, SOCKET_HALF, [0.02, 0.02, 0.02], [50, 90, 210]),
                ]
            }
        };
        let arms = HOME.map(|pos| Arm { pos, grip: 1.0 });
        Self { task, arms, bodies, image_size, max_reward: 0 }
    }

    pub fn task(&self) -> Task {
        self.task
    }

    /// The highest reward reached so far this episode.
    pub fn max_reward(&self) -> u8 {
        self.max_reward
    }

    pub fn success(&self) -> bool {
        self.max_reward == 4
    }

    pub fn observation(&self) -> Observation {
        let mut state = [0f32; STATE_DIM];
        for (a, arm) in self.arms.iter().enumerate() {
            for i in 0..3 {
                state[a * ARM_DIM + i] = arm.pos[i] as f32;
            }
            state[a * ARM_DIM + 3] = arm.grip as f32;
        }
        let mut env_state = [0f32; ENV_STATE_DIM];
        for (b, body) in self.bodies.iter().enumerate() {
            for i in 0..3 {
                env_state[b * 3 + i] = body.pos[i] as f32;
            }
        }
        env_state[6 + self.task as usize] = 1.0;
        let image = self.image_size.map(|(h, w)| render::top_camera(self, h, w));
        Observation { state, env_state, image }
    }

    /// Applies one action (targets `[left x, y, z, g, right x, y, z, g]`) and returns the reward 0–4.
    /// Non-finite targets hold the arm where it is.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) -> u8 {
        for a in 0..2 {
            let target: [f64; ARM_DIM] = std::array::from_fn(|i| action[a * ARM_DIM + i] as f64);
            if target.iter().all(|v| v.is_finite()) {
                self.move_arm(a, &target);
            }
        }
        self.settle();
        let reward = self.reward();
        self.max_reward = self.max_reward.max(reward);
        reward
    }

    fn move_arm(&mut self, a: usize, target: &[f64; ARM_DIM]) {
        let arm = &mut self.arms[a];
        let delta: [f64; 3] = std::array::from_fn(|i| target[i].clamp(WORKSPACE_MIN[i], WORKSPACE_MAX[i]) - arm.pos[i]);
        let norm = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        let scale = if norm > MAX_SPEED { MAX_SPEED / norm } else { 1.0 };
        for (p, d) in arm.pos.iter_mut().zip(delta) {
            *p += d * scale;
        }
        // A held object cannot go through the table: the arm stops where the object's bottom touches it.
        for body in &self.bodies {
            if body.leader == Some(a) {
                let offset = body.held[a].expect("the leader holds the body");
                arm.pos[2] = arm.pos[2].max(body.half[2] - offset[2]);
            }
        }
        let was_closed = arm.grip < GRASP_THRESHOLD;
        arm.grip += (target[3].clamp(0.0, 1.0) - arm.grip).clamp(-GRIPPER_SPEED, GRIPPER_SPEED);
        let closed = arm.grip < GRASP_THRESHOLD;
        let ee = arm.pos;
        if closed && !was_closed {
            // Closing: grasp the nearest object whose grasp zone holds the effector.
            let nearest = self
                .bodies
                .iter()
                .enumerate()
                .filter(|(_, b)| b.in_grasp_zone(&ee))
                .min_by(|(_, x), (_, y)| dist2(&x.pos, &ee).total_cmp(&dist2(&y.pos, &ee)))
                .map(|(i, _)| i);
            if let Some(i) = nearest {
                let body = &mut self.bodies[i];
                body.held[a] = Some(std::array::from_fn(|k| body.pos[k] - ee[k]));
                body.leader.get_or_insert(a);
            }
        } else if !closed && was_closed {
            for body in &mut self.bodies {
                if body.held[a].take().is_some() && body.leader == Some(a) {
                    body.leader = (0..2).find(|&o| body.held[o].is_some());
                    // The new leader keeps the object where it is: its offset is re-taken now.
                    if let Some(o) = body.leader {
                        let ee = self.arms[o].pos;
                        body.held[o] = Some(std::array::from_fn(|k| body.pos[k] - ee[k]));
                    }
                }
            }
        }
    }

    /// Held objects follow their leader; free ones fall; the peg stops at the socket unless aligned.
    fn settle(&mut self) {
        for body in &mut self.bodies {
            match body.leader {
                Some(a) => {
                    let offset = body.held[a].expect("the leader holds the body");
                    body.pos = std::array::from_fn(|k| self.arms[a].pos[k] + offset[k]);
                }
                None => body.pos[2] = (body.pos[2] - FALL_PER_STEP).max(body.half[2]),
            }
        }
        if self.task == Task::Insertion {
            let penetration = self.insertion_geometry().blocked_penetration;
            if penetration > 0.0 {
                // Contact: push the peg (and the arm leading it) back out to the socket's face.
                let peg = &mut self.bodies[0];
                peg.pos[0] += penetration;
                if let Some(a) = peg.leader {
                    self.arms[a].pos[0] += penetration;
                }
            }
        }
    }

    /// Where the peg is relative to the socket's hole.
    pub fn insertion_geometry(&self) -> InsertionGeometry {
        let (peg, socket) = (&self.bodies[0], &self.bodies[1]);
        let opening = socket.pos[0] + SOCKET_HALF[0];
        let tip = peg.pos[0] - PEG_HALF[0];
        let depth = opening - tip;
        let (dy, dz) = ((peg.pos[1] - socket.pos[1]).abs(), (peg.pos[2] - socket.pos[2]).abs());
        let play = HOLE_HALF_WIDTH - PEG_HALF[1];
        let aligned = dy <= play && dz <= play;
        let facing = dy < SOCKET_HALF[1] + PEG_HALF[1] && dz < SOCKET_HALF[2] + PEG_HALF[2];
        let blocked_penetration = if facing && depth > 0.0 {
            if aligned {
                (depth - HOLE_DEPTH).max(0.0)
            } else {
                depth
            }
        } else {
            0.0
        };
        InsertionGeometry { depth, aligned, touching: facing && depth >= -TABLE_CONTACT, blocked_penetration }
    }

    fn reward(&self) -> u8 {
        match self.task {
            Task::TransferCube => {
                let cube = &self.bodies[0];
                let (left, right) = (cube.held_by(LEFT), cube.held_by(RIGHT));
                if left && !right && !cube.on_table() {
                    4
                } else if left {
                    3
                } else if right && !cube.on_table() {
                    2
                } else {
                    right as u8
                }
            }
            Task::Insertion => {
                let (peg, socket) = (&self.bodies[0], &self.bodies[1]);
                if !(peg.held_by(RIGHT) && socket.held_by(LEFT)) {
                    return 0;
                }
                if peg.on_table() || socket.on_table() {
                    return 1;
                }
                let g = self.insertion_geometry();
                if g.aligned && g.depth >= INSERTED_DEPTH {
                    4
                } else if g.touching {
                    3
                } else {
                    2
                }
            }
        }
    }
}

/// The peg relative to the socket (insertion).
#[derive(Debug, Clone, Copy)]
pub struct InsertionGeometry {
    /// How far the peg's tip is past the hole's opening (negative: in front of it).
    pub depth: f64,
    /// Whether the peg is within the hole's play in y and z.
    pub aligned: bool,
    pub touching: bool,
    /// How far the peg went into solid material this step (to be undone).
    blocked_penetration: f64,
}

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn action(left: [f64; 4], right: [f64; 4]) -> [f32; ACTION_DIM] {
        std::array::from_fn(|i| if i < 4 { left[i] as f32 } else { right[i - 4] as f32 })
    }

    #[test]
    fn arms_move_at_bounded_speed_toward_their_targets() {
        let mut env = Env::new(Task::TransferCube, 1, None);
        let start = env.arms[RIGHT].pos;
        env.step(&action([-0.3, 0.0, 0.2, 1.0], [0.3, 0.3, 0.2, 1.0]));
        let moved = dist2(&env.arms[RIGHT].pos, &start).sqrt();
        assert!((moved - MAX_SPEED).abs() < 1e-9, "{moved}");
        for _ in 0..40 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [0.3, 0.3, 0.2, 1.0]));
        }
        assert!(dist2(&env.arms[RIGHT].pos, &[0.3, 0.3, 0.2]) < 1e-12, "reached the target (given in f32)");
    }

    #[test]
    fn a_grasp_needs_the_gripper_to_close_inside_the_zone() {
        let mut env = Env::new(Task::TransferCube, 3, None);
        let cube = env.bodies[0].pos;
        // Closing far away grasps nothing, and moving onto the cube closed does not either.
        for _ in 0..5 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [0.3, 0.0, 0.2, 0.0]));
        }
        for _ in 0..60 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [cube[0], cube[1], cube[2], 0.0]));
        }
        assert!(!env.bodies[0].held_by(RIGHT));
        // Open, then close there: grasped, and lifting lifts it with its offset.
        for _ in 0..5 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [cube[0], cube[1], cube[2], 1.0]));
        }
        for _ in 0..5 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [cube[0] + 0.004, cube[1], cube[2], 0.0]));
        }
        assert!(env.bodies[0].held_by(RIGHT));
        assert_eq!(env.reward(), 1);
        for _ in 0..20 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [cube[0], cube[1], 0.15, 0.0]));
        }
        assert_eq!(env.reward(), 2);
        assert!((env.bodies[0].pos[2] - env.arms[RIGHT].pos[2]).abs() < 1e-9);
        // Released, it falls back to the table.
        for _ in 0..20 {
            env.step(&action([-0.3, 0.0, 0.2, 1.0], [cube[0], cube[1], 0.15, 1.0]));
        }
        assert!(env.bodies[0].on_table());
        assert_eq!(env.reward(), 0);
    }

    #[test]
    fn a_misaligned_peg_stops_at_the_socket_face_and_an_aligned_one_goes_in() {
        for (offset, inserted) in [(0.0, true), (0.004, true), (0.009, false)] {
            let mut env = Env::new(Task::Insertion, 7, None);
            // Put both objects in the grippers directly, facing each other.
            let socket = [-0.1, 0.0, 0.15];
            let peg = [socket[0] + SOCKET_HALF[0] + PEG_HALF[0] + 0.02, offset, 0.15];
            env.arms[LEFT].pos = socket;
            env.arms[RIGHT].pos = peg;
            env.bodies[0].pos = peg;
            env.bodies[1].pos = socket;
            for (body, arm) in [(0, RIGHT), (1, LEFT)] {
                env.arms[arm].grip = 0.0;
                env.bodies[body].held[arm] = Some([0.0; 3]);
                env.bodies[body].leader = Some(arm);
            }
            let hold = |x: f64| action([socket[0], socket[1], socket[2], 0.0], [x, offset, peg[2], 0.0]);
            env.step(&hold(peg[0]));
            assert_eq!(env.reward(), 2);
            for _ in 0..20 {
                env.step(&hold(peg[0] - 0.06));
            }
            let g = env.insertion_geometry();
            assert_eq!(env.success(), inserted, "offset {offset}: depth {}", g.depth);
            if !inserted {
                assert!(g.depth.abs() < 1e-9 && g.touching && env.reward() == 3, "blocked at the face: {g:?}");
            }
        }
    }

    #[test]
    fn env_specs_parse() {
        assert_eq!(Task::parse_env("builtin:all").unwrap(), Task::ALL.to_vec());
        assert_eq!(Task::parse_env("builtin:insertion,transfer-cube").unwrap(), vec![Task::Insertion, Task::TransferCube]);
        assert_eq!(Task::parse_env("builtin:insertion, builtin:transfer-cube,").unwrap(), vec![Task::Insertion, Task::TransferCube]);
        assert_eq!(Task::parse_env("builtin:insertion,all").unwrap(), vec![Task::Insertion, Task::TransferCube]);
        assert!(Task::parse_env("aloha:insertion").unwrap_err().contains("not built in"));
        assert!(Task::parse_env("builtin:stack").unwrap_err().contains("transfer-cube"));
    }
}
