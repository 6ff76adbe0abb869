"""gym-aloha's two bimanual tasks, built directly on dm_control, and scripted experts for them.

Why not `gym.make`: `AlohaEnv` renders three 480×640 cameras with shadows and 4× MSAA on every step
(≈4 steps/s on this CPU). The benchmark env here is the same physics (gym-aloha's joint-space XMLs), the
same task classes (reset, action mapping, reward 0–4) and the same seed → object pose
(`gym_aloha.utils.sample_box_pose` / `sample_insertion_pose`, as `AlohaEnv.reset(seed)`), but it renders
only what the policy reads: nothing, or the `top` camera without shadows or multisampling.

Experts (ACT's recipe, our own waypoints): an end-effector trajectory is scripted from the object pose
in gym-aloha's mocap (end-effector) env, the joint positions it produces are recorded, and that joint
trajectory is replayed as actions in the joint-space benchmark env with the same object pose. Only replays
that reach reward 4 are kept.
"""

import collections

import numpy as np
from dm_control import mujoco
from dm_control.rl import control

from gym_aloha import constants
from gym_aloha.tasks import sim as joint_tasks
from gym_aloha.tasks import sim_end_effector as ee_tasks
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

TASKS = {
    "transfer-cube": {
        "gym_id": "gym_aloha/AlohaTransferCube-v0",
        "xml": "bimanual_viperx_transfer_cube.xml",
        "ee_xml": "bimanual_viperx_end_effector_transfer_cube.xml",
        "instruction": "pick up the cube with the right arm and hand it over to the left arm",
        "env_state_dim": 7,
    },
    "insertion": {
        "gym_id": "gym_aloha/AlohaInsertion-v0",
        "xml": "bimanual_viperx_insertion.xml",
        "ee_xml": "bimanual_viperx_end_effector_insertion.xml",
        "instruction": "grasp the peg with the right arm and the socket with the left arm and insert the peg into the socket",
        "env_state_dim": 14,
    },
}
# One observation space for both tasks (a policy trained jointly on them): the task's object state zero-padded
# to the widest task's (14: peg + socket; the cube's 7 sit where the peg's are, both being what the right hand
# picks) followed by a one-hot of the task in TASKS order. The one-hot tells the tasks apart explicitly, as the
# paper's instruction would, without a language encoder in the state-based ACT.
OBJECT_STATE_DIM = max(t["env_state_dim"] for t in TASKS.values())
JOINT_ENV_STATE_DIM = OBJECT_STATE_DIM + len(TASKS)


def joint_env_state(task, env_state):
    """The joint layout of `env_state` ((E,) or (T, E), the task's own object state): (…, JOINT_ENV_STATE_DIM)."""
    env_state = np.asarray(env_state, dtype=np.float64)
    width = TASKS[task]["env_state_dim"]
    if env_state.shape[-1] != width:
        raise ValueError(f"{task}: object state has {env_state.shape[-1]} values, expected {width}")
    out = np.zeros(env_state.shape[:-1] + (JOINT_ENV_STATE_DIM,))
    out[..., :width] = env_state
    out[..., OBJECT_STATE_DIM + list(TASKS).index(task)] = 1.0
    return out


def env_state_layout(task, width):
    """Which layout a policy reading a `width`-wide environment state expects on `task`: "task" (the task's
    own object state) or "joint" ([`joint_env_state`]); a ValueError names both widths otherwise."""
    if width == TASKS[task]["env_state_dim"]:
        return "task"
    if width == JOINT_ENV_STATE_DIM:
        return "joint"
    raise ValueError(f"the policy reads a {width}-d environment state; {task} has {TASKS[task]['env_state_dim']} (its own) or {JOINT_ENV_STATE_DIM} (the joint layout of both tasks)")


MAX_REWARD = 4
EPISODE_STEPS = 400  # gym-aloha registers 300, too short: the scripted insertion first succeeds near step 340
# MuJoCo 3.x makes the EE XMLs' soft mocap weld (solimp .25 .25) let the wrist sag ≈25° and grasps miss;
# a stiff weld restores the behaviour the XMLs were tuned for (MuJoCo 2.x).
STIFF_WELD_SOLIMP = [0.9, 0.95, 0.001, 0.5, 2]


def object_pose(task, seed):
    """The initial object pose(s) `AlohaEnv.reset(seed)` would use: (7,) cube or (14,) peg + socket."""
    if task == "transfer-cube":
        return sample_box_pose(seed)
    return np.concatenate(sample_insertion_pose(seed))


def _fast_rendering(physics):
    physics.model.vis.quality.offsamples = 0
    physics.model.light_castshadow[:] = 0


def _observation(physics, task, camera):
    obs = collections.OrderedDict()
    obs["qpos"] = task.get_qpos(physics)
    obs["env_state"] = physics.data.qpos.copy()[16:]
    if camera is not None:
        obs["top"] = physics.render(height=camera[0], width=camera[1], camera_id="top")
    return obs


def _joint_task_class(base):
    class Task(base):
        """gym-aloha's joint-space task, rendering only the `top` camera and only when asked."""

        def __init__(self, camera):
            super().__init__(random=np.random.RandomState(0))
            self.camera = camera

        def get_observation(self, physics):
            return _observation(physics, self, self.camera)

    return Task


_JOINT_TASKS = {"transfer-cube": _joint_task_class(joint_tasks.TransferCubeTask), "insertion": _joint_task_class(joint_tasks.InsertionTask)}


class BenchmarkEnv:
    """The joint-space benchmark env of one task. `reset(seed)` → obs; `step(action)` → (obs, reward).

    obs: `qpos` (14,) float64 = gym-aloha's `agent_pos`; `env_state` = physics qpos after the 16 robot joints
    (7 cube, or 7 peg + 7 socket); `top` uint8 (H, W, 3) when `camera=(H, W)`.
    """

    def __init__(self, task, camera=None):
        if task not in TASKS:
            raise ValueError(f"unknown task '{task}': expected one of {', '.join(TASKS)}")
        self.task = task
        physics = mujoco.Physics.from_xml_path(str(constants.ASSETS_DIR / TASKS[task]["xml"]))
        if camera is not None:
            _fast_rendering(physics)
        self.env = control.Environment(physics, _JOINT_TASKS[task](camera), float("inf"), control_timestep=constants.DT, n_sub_steps=None, flat_observation=False)

    def reset(self, seed):
        # gym-aloha's joint tasks read the initial object pose from this module-level slot.
        joint_tasks.BOX_POSE[0] = object_pose(self.task, seed)
        return self.env.reset().observation

    def step(self, action):
        ts = self.env.step(np.asarray(action, dtype=np.float64))
        return ts.observation, float(ts.reward)


# --- scripted experts in end-effector space -------------------------------------------------------


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _axis_angle(axis, degrees):
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * np.asarray(axis, dtype=float)])


def _ee_task_class(base):
    class Task(base):
        """gym-aloha's end-effector task with a seeded object pose, the stiff weld and no rendering."""

        def __init__(self):
            super().__init__(random=np.random.RandomState(0))
            self.pose = None

        def initialize_episode(self, physics):
            # gym-aloha's EE tasks sample the pose from numpy's global RNG; we set the seeded one instead.
            self.initialize_robots(physics)
            physics.data.qpos[16:] = self.pose
            physics.model.eq_solimp[:] = STIFF_WELD_SOLIMP
            ee_tasks.BimanualViperXEndEffectorTask.initialize_episode(self, physics)

        def get_observation(self, physics):
            obs = _observation(physics, self, None)
            obs["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
            obs["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
            obs["gripper_ctrl"] = physics.data.ctrl.copy()
            return obs

    return Task


_EE_TASKS = {"transfer-cube": _ee_task_class(ee_tasks.TransferCubeEndEffectorTask), "insertion": _ee_task_class(ee_tasks.InsertionEndEffectorTask)}


def _waypoints(task, start_left, start_right, objects, rng):
    """Per arm, (step, xyz, quat, gripper) waypoints for one episode, from the initial object pose.

    The gripper value is gym-aloha's normalized opening (1 open, 0 closed). Small seeded jitter on grasp
    points and meeting point makes the demonstrations varied, as a human's would be.
    """
    jitter = lambda s: rng.uniform(-s, s, size=3)
    L0 = (start_left[:3], start_left[3:])
    R0 = (start_right[:3], start_right[3:])
    # Hand orientations as rotations of the start pose (gym-aloha starts both hands level, quat identity).
    down_right = _quat_mul(R0[1], _axis_angle([0, 1, 0], -60))  # right hand tilted to reach down onto the object
    down_left = _quat_mul(L0[1], _axis_angle([0, 1, 0], 60))
    if task == "transfer-cube":
        cube = objects[:3]
        meet = np.array([0.0, 0.5, 0.25]) + jitter(0.01) * [1, 1, 0.5]
        grasp = cube + jitter(0.004) * [1, 1, 0]
        facing = _quat_mul(L0[1], _axis_angle([1, 0, 0], 90))  # left hand turned to take the cube from the side
        right = [
            (0, *R0, 1),
            (90, grasp + [0, 0, 0.08], down_right, 1),  # above the cube
            (130, grasp + [0, 0, -0.015], down_right, 1),  # down around it
            (170, grasp + [0, 0, -0.015], down_right, 0),  # close
            (200, meet + [0.05, 0, 0], R0[1], 0),  # lift and carry towards the middle
            (220, meet, R0[1], 0),
            (310, meet, R0[1], 0),
            (315, meet, R0[1], 1),  # let go once the left hand holds it
            (360, meet + [0.1, 0, 0], R0[1], 1),  # move away
            (EPISODE_STEPS, meet + [0.1, 0, 0], R0[1], 1),
        ]
        left = [
            (0, *L0, 0),
            (100, meet + [-0.1, 0, -0.02], facing, 1),  # wait beside the meeting point, open
            (260, meet + [0.02, 0, -0.02], facing, 1),  # reach around the cube
            (310, meet + [0.02, 0, -0.02], facing, 0),  # close
            (360, meet + [-0.1, 0, -0.02], facing, 0),  # pull it away
            (EPISODE_STEPS, meet + [-0.1, 0, -0.02], facing, 0),
        ]
    else:
        peg, socket = objects[:3], objects[7:10]
        meet = np.array([0.0, 0.5, 0.15]) + jitter(0.01) * [1, 1, 0.5]
        # Grasp both at the same height above their resting centres (the peg rests at z = 0.01, the socket,
        # standing on its lower wall, at 0.022), so that both hang alike in the hands and meet level.
        peg_grasp = np.array([peg[0], peg[1], 0.01 + 0.04]) + jitter(0.004) * [1, 0, 0]
        socket_grasp = np.array([socket[0], socket[1], 0.022 + 0.04]) + jitter(0.004) * [1, 0, 0]
        right = [
            (0, *R0, 1),
            (120, peg_grasp + [0, 0, 0.08], down_right, 1),
            (170, peg_grasp + [0, 0, -0.03], down_right, 1),
            (220, peg_grasp + [0, 0, -0.03], down_right, 0),
            (285, meet + [0.1, 0, 0], down_right, 0),  # lift, hold out the peg (keeping the hand's tilt keeps it level)
            (340, meet + [0.05, 0, 0], down_right, 0),  # push it into the socket
            (EPISODE_STEPS, meet + [0.05, 0, 0], down_right, 0),
        ]
        left = [
            (0, *L0, 1),
            (120, socket_grasp + [0, 0, 0.08], down_left, 1),
            (170, socket_grasp + [0, 0, -0.03], down_left, 1),
            (220, socket_grasp + [0, 0, -0.03], down_left, 0),
            (285, meet + [-0.1, 0, 0], down_left, 0),
            (340, meet + [-0.05, 0, 0], down_left, 0),
            (EPISODE_STEPS, meet + [-0.05, 0, 0], down_left, 0),
        ]
    return left, right


# The experts' phases, from the waypoint steps in _waypoints, under names both tasks share: the right hand
# (and in insertion the left too) approaches above its object, descends, closes, lifts and carries it to the
# meeting point; "meet" is the handover (the left hand reaches around the cube and closes) or the insertion
# (both push together); "finish" is the cube released and both hands moving apart, or the insertion held.
EXPERT_PHASES = {
    "transfer-cube": [(0, "approach"), (90, "descend"), (130, "close"), (170, "lift-carry"), (220, "meet"), (315, "finish")],
    "insertion": [(0, "approach"), (120, "descend"), (170, "close"), (220, "lift-carry"), (285, "meet"), (340, "finish")],
}
PHASE_NAMES = [name for _, name in EXPERT_PHASES["insertion"]]


def expert_phase(task, step):
    """The expert's phase at `step` of an episode of `task`."""
    return [name for start, name in EXPERT_PHASES[task] if start <= step][-1]


def _interpolate(waypoints, t):
    """Linear interpolation between the waypoints around step t (xyz, quat and gripper alike)."""
    for (t0, p0, q0, g0), (t1, p1, q1, g1) in zip(waypoints, waypoints[1:]):
        if t0 <= t <= t1:
            f = (t - t0) / (t1 - t0)
            quat = (1 - f) * np.asarray(q0) + f * np.asarray(q1)
            return np.concatenate([(1 - f) * np.asarray(p0) + f * np.asarray(p1), quat / np.linalg.norm(quat), [(1 - f) * g0 + f * g1]])
    raise ValueError(f"step {t} is outside the waypoints")


def expert_joint_trajectory(task, seed, jitter_seed):
    """Runs the scripted end-effector expert for the object pose of `seed`; returns (EPISODE_STEPS, 14) joint
    actions: the joint positions the arms reached after each step, with the gripper entries replaced by the
    commanded normalized gripper opening (what a joint-space action means for the gripper)."""
    t = _EE_TASKS[task]()
    t.pose = object_pose(task, seed)
    physics = mujoco.Physics.from_xml_path(str(constants.ASSETS_DIR / TASKS[task]["ee_xml"]))
    env = control.Environment(physics, t, float("inf"), control_timestep=constants.DT, n_sub_steps=None, flat_observation=False)
    obs = env.reset().observation
    left, right = _waypoints(task, obs["mocap_pose_left"], obs["mocap_pose_right"], t.pose, np.random.RandomState(jitter_seed))
    actions = []
    for step in range(EPISODE_STEPS):
        a_left, a_right = _interpolate(left, step), _interpolate(right, step)
        obs = env.step(np.concatenate([a_left, a_right])).observation
        joints = obs["qpos"].copy()
        joints[6], joints[13] = a_left[7], a_right[7]
        actions.append(joints)
    return np.stack(actions)


def record_demo(task, seed, camera=None, jitter_seed=None):
    """One expert demonstration in the benchmark env: dict of `state` (T, 14), `env_state` (T, E), `action`
    (T, 14), `top` (T, H, W, 3) uint8 when a camera is asked for, and `max_reward`."""
    actions = expert_joint_trajectory(task, seed, seed if jitter_seed is None else jitter_seed)
    env = BenchmarkEnv(task, camera)
    obs = env.reset(seed)
    frames = collections.defaultdict(list)
    max_reward = 0.0
    for a in actions:
        frames["state"].append(obs["qpos"])
        frames["env_state"].append(obs["env_state"])
        if camera is not None:
            frames["top"].append(obs["top"])
        obs, reward = env.step(a)
        max_reward = max(max_reward, reward)
    demo = {k: np.stack(v) for k, v in frames.items()}
    demo["action"] = actions
    demo["max_reward"] = max_reward
    return demo
