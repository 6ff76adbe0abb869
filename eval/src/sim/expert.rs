//! Scripted experts: a plan of waypoint segments per task, each labelled with the stage it belongs to.
//!
//! A segment's goal is computed from the world when the segment starts (the cube where it lies now, the
//! offset the grasp actually left), so every stage corrects what the previous one left over; within a
//! segment the commanded pose eases from where it was to the goal. Seeded noise moves the waypoints (grasp
//! points, meeting point) and stretches the segments, so demonstrations vary like human ones.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{Env, Task, ACTION_DIM, ARM_DIM, HOME, LEFT, PEG_HALF, RIGHT, SOCKET_HALF};

/// Commanded targets of both arms: `[left x, y, z, g, right x, y, z, g]`.
type Command = [f64; ACTION_DIM];

/// Per-episode randomness of the plan, drawn once.
#[derive(Debug, Clone)]
struct Params {
    /// Where the arms meet (the cube's hand-over point, or the socket's pose for insertion).
    meet: [f64; 3],
    /// Per arm: where above the object to approach, and how far off-centre to grasp.
    approach_jitter: [[f64; 2]; 2],
    grasp_jitter: [[f64; 3]; 2],
}

struct Segment {
    stage: &'static str,
    steps: usize,
    goal: fn(&Env, &Command, &Params) -> Command,
}

fn set_arm(cmd: &mut Command, a: usize, pose: [f64; 3], grip: f64) {
    cmd[a * ARM_DIM..a * ARM_DIM + 3].copy_from_slice(&pose);
    cmd[a * ARM_DIM + 3] = grip;
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| a[i] + b[i])
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| a[i] - b[i])
}

/// The effector pose that puts body `b`, held by arm `a`, at `place` (keeping the grasp's offset).
fn effector_for(env: &Env, a: usize, b: usize, place: [f64; 3]) -> [f64; 3] {
    sub(place, sub(env.bodies[b].pos, env.arms[a].pos))
}

fn keep(_: &Env, cmd: &Command, _: &Params) -> Command {
    *cmd
}

fn above(env: &Env, b: usize, jitter: [f64; 2]) -> [f64; 3] {
    let p = env.bodies[b].pos;
    [p[0] + jitter[0], p[1] + jitter[1], p[2] + 0.07]
}

const TRANSFER: &[Segment] = &[
    Segment {
        stage: "approach",
        steps: 30,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, above(env, 0, p.approach_jitter[RIGHT]), 1.0);
            set_arm(&mut c, LEFT, add(p.meet, [-0.12, 0.0, 0.0]), 1.0);
            c
        },
    },
    Segment {
        stage: "grasp",
        steps: 15,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, add(env.bodies[0].pos, p.grasp_jitter[RIGHT]), 1.0);
            c
        },
    },
    Segment {
        stage: "grasp",
        steps: 8,
        goal: |_, cmd, _| {
            let mut c = *cmd;
            c[RIGHT * ARM_DIM + 3] = 0.0;
            c
        },
    },
    Segment {
        stage: "lift",
        steps: 15,
        goal: |_, cmd, p| {
            let mut c = *cmd;
            c[RIGHT * ARM_DIM + 2] = p.meet[2];
            c
        },
    },
    Segment {
        stage: "hand-over",
        steps: 30,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, effector_for(env, RIGHT, 0, p.meet), 0.0);
            c
        },
    },
    Segment {
        stage: "hand-over",
        steps: 15,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, LEFT, add(env.bodies[0].pos, add([-0.01, 0.0, 0.0], p.grasp_jitter[LEFT])), 1.0);
            c
        },
    },
    Segment {
        stage: "transfer",
        steps: 8,
        goal: |_, cmd, _| {
            let mut c = *cmd;
            c[LEFT * ARM_DIM + 3] = 0.0;
            c
        },
    },
    Segment {
        stage: "release",
        steps: 8,
        goal: |_, cmd, _| {
            let mut c = *cmd;
            c[RIGHT * ARM_DIM + 3] = 1.0;
            c
        },
    },
    Segment {
        stage: "retreat",
        steps: 20,
        goal: |_, cmd, _| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, HOME[RIGHT], 1.0);
            c[LEFT * ARM_DIM] -= 0.05;
            c
        },
    },
];

/// The peg's centre when its tip is `gap` in front of the socket's opening (negative: inside).
fn peg_before_socket(socket: [f64; 3], gap: f64) -> [f64; 3] {
    [socket[0] + SOCKET_HALF[0] + PEG_HALF[0] + gap, socket[1], socket[2]]
}

const INSERTION: &[Segment] = &[
    Segment {
        stage: "approach",
        steps: 30,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, above(env, 0, p.approach_jitter[RIGHT]), 1.0);
            set_arm(&mut c, LEFT, above(env, 1, p.approach_jitter[LEFT]), 1.0);
            c
        },
    },
    Segment {
        stage: "grasp",
        steps: 15,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, add(env.bodies[0].pos, p.grasp_jitter[RIGHT]), 1.0);
            set_arm(&mut c, LEFT, add(env.bodies[1].pos, p.grasp_jitter[LEFT]), 1.0);
            c
        },
    },
    Segment {
        stage: "grasp",
        steps: 8,
        goal: |_, cmd, _| {
            let mut c = *cmd;
            c[RIGHT * ARM_DIM + 3] = 0.0;
            c[LEFT * ARM_DIM + 3] = 0.0;
            c
        },
    },
    Segment {
        stage: "lift",
        steps: 15,
        goal: |_, cmd, p| {
            let mut c = *cmd;
            c[RIGHT * ARM_DIM + 2] = p.meet[2];
            c[LEFT * ARM_DIM + 2] = p.meet[2];
            c
        },
    },
    Segment {
        stage: "align",
        steps: 35,
        goal: |env, cmd, p| {
            let mut c = *cmd;
            set_arm(&mut c, LEFT, effector_for(env, LEFT, 1, p.meet), 0.0);
            set_arm(&mut c, RIGHT, effector_for(env, RIGHT, 0, peg_before_socket(p.meet, 0.03)), 0.0);
            c
        },
    },
    Segment {
        stage: "insert",
        steps: 25,
        goal: |env, cmd, _| {
            let mut c = *cmd;
            set_arm(&mut c, RIGHT, effector_for(env, RIGHT, 0, peg_before_socket(env.bodies[1].pos, -0.035)), 0.0);
            c
        },
    },
    Segment { stage: "insert", steps: 1, goal: keep },
];

fn plan(task: Task) -> &'static [Segment] {
    match task {
        Task::TransferCube => TRANSFER,
        Task::Insertion => INSERTION,
    }
}

/// A scripted expert for one episode.
pub struct Expert {
    plan: &'static [Segment],
    /// Each segment's length after the seeded stretch.
    steps: Vec<usize>,
    params: Params,
    segment: usize,
    t: usize,
    start: Command,
    goal: Command,
    cmd: Command,
}

impl Expert {
    /// The expert for `env`'s task, starting from its arms' current pose; `seed` draws the plan's noise.
    pub fn new(env: &Env, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ 0xe4_9e27);
        let mut j = |r: f64| rng.random_range(-r..r);
        let params = match env.task() {
            Task::TransferCube => Params {
                meet: [j(0.03), j(0.05), 0.18 + j(0.02)],
                approach_jitter: [[0.0; 2], [j(0.01), j(0.01)]],
                grasp_jitter: [[0.0, j(0.003), j(0.003)], [j(0.004), j(0.004), j(0.003)]],
            },
            Task::Insertion => Params {
                meet: [-0.10 + j(0.02), j(0.04), 0.17 + j(0.02)],
                approach_jitter: [[j(0.01), j(0.01)], [j(0.01), j(0.01)]],
                grasp_jitter: [[j(0.006), j(0.004), j(0.004)], [j(0.01), j(0.003), j(0.003)]],
            },
        };
        let plan = plan(env.task());
        let steps = plan.iter().map(|s| ((s.steps as f64) * rng.random_range(0.9..1.1)).round().max(1.0) as usize).collect();
        let mut cmd = [0.0; ACTION_DIM];
        for a in 0..2 {
            set_arm(&mut cmd, a, env.arms[a].pos, env.arms[a].grip);
        }
        Self { plan, steps, params, segment: 0, t: 0, start: cmd, goal: cmd, cmd }
    }

    /// The stage labels a task's expert records, in order.
    pub fn stages(task: Task) -> Vec<&'static str> {
        let mut out: Vec<&'static str> = Vec::new();
        for s in plan(task) {
            if !out.contains(&s.stage) {
                out.push(s.stage);
            }
        }
        out
    }

    /// The action for the current step and the stage it belongs to.
    pub fn act(&mut self, env: &Env) -> ([f32; ACTION_DIM], &'static str) {
        let Some(segment) = self.plan.get(self.segment) else {
            // The plan is done: hold the last command.
            return (self.cmd.map(|v| v as f32), self.plan.last().expect("non-empty plan").stage);
        };
        if self.t == 0 {
            self.start = self.cmd;
            self.goal = (segment.goal)(env, &self.cmd, &self.params);
        }
        self.t += 1;
        let s = self.t as f64 / self.steps[self.segment] as f64;
        let ease = 0.5 - 0.5 * (std::f64::consts::PI * s).cos();
        self.cmd = std::array::from_fn(|i| self.start[i] + (self.goal[i] - self.start[i]) * ease);
        let stage = segment.stage;
        if self.t == self.steps[self.segment] {
            self.segment += 1;
            self.t = 0;
        }
        (self.cmd.map(|v| v as f32), stage)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Success rate of the expert over `n` seeded episodes.
    fn success_rate(task: Task, n: u64) -> f64 {
        let mut ok = 0;
        for seed in 0..n {
            let mut env = Env::new(task, seed, None);
            let mut expert = Expert::new(&env, seed);
            for _ in 0..task.episode_len() {
                let (a, _) = expert.act(&env);
                env.step(&a);
            }
            ok += env.success() as usize;
        }
        ok as f64 / n as f64
    }

    #[test]
    fn experts_succeed_at_least_95_percent_of_the_time() {
        for task in Task::ALL {
            let rate = success_rate(task, 300);
            eprintln!("{}: expert success {rate:.3} over 300 seeds", task.name());
            assert!(rate >= 0.95, "{}: expert success {rate}", task.name());
        }
    }

    #[test]
    fn stages_come_in_plan_order() {
        assert_eq!(Expert::stages(Task::TransferCube), ["approach", "grasp", "lift", "hand-over", "transfer", "release", "retreat"]);
        assert_eq!(Expert::stages(Task::Insertion), ["approach", "grasp", "lift", "align", "insert"]);
    }
}
