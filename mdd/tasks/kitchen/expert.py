"""A scripted Franka Kitchen demonstrator: end-effector waypoints tracked through MuJoCo Jacobians.

Each of the seven subtasks is a short list of phases (reach, grasp, pull along the door's
arc, release, back off). A phase names an end-effector target position and orientation and a
gripper command; the arm follows it by damped least squares on the end-effector site's
Jacobian, with the joints that would leave their limits frozen, gravity compensated for the
position servos, and the result expressed as FrankaKitchen's joint-velocity action. Targets are
recomputed every step from the live object poses, so the script closes the loop around the
objects it moves. Per-demonstration jitter of the waypoints and Gaussian action noise make the
demonstrations vary; the environment's own completion test decides success.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import mujoco
import numpy as np

SUBTASKS = ("microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet",
            "bottom burner", "top burner")
OPEN, CLOSE = 1.0, -1.0
MAX_STEP = 0.05  # largest end-effector displacement asked for in one env step (m)
MAX_TURN = 0.2  # largest orientation correction asked for in one env step (rad)
DAMPING = 0.05
NULLSPACE_GAIN = 0.05
LIMIT_GAIN = 0.3
MICROWAVE_YAW = 0.3  # hand turned toward the microwave: straight on, the arm hits its joint limits

Vec = np.ndarray
Target = Callable[["Scene"], Vec]


def _quat_rotate(quat: Vec, axis: Sequence[float], angle: float) -> Vec:
    r = np.zeros(4)
    mujoco.mju_axisAngle2Quat(r, np.asarray(axis, float), angle)
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, r, quat)
    return out


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Scene:
    """Named views into the kitchen's MuJoCo state and the arm's differential IK."""

    def __init__(self, env):
        u = env.unwrapped
        self.model, self.data = u.model, u.data
        self.dt = u.robot_env.dt
        self.ee = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        bound = u.robot_env.robot_pos_bound[:7]
        margin = 0.02
        self.q_low = np.maximum(self.model.jnt_range[:7, 0], bound[:, 0]) + margin
        self.q_high = np.minimum(self.model.jnt_range[:7, 1], bound[:, 1]) - margin
        self.kp = self.model.actuator_gainprm[:7, 0].copy()
        self.reset()

    def reset(self) -> None:
        self.q_home = self.data.qpos[:7].copy()
        self.home_quat = self.ee_quat()

    def site(self, name: str) -> Vec:
        return self.data.site_xpos[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)].copy()

    def joint(self, name: str) -> float:
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def kettle_pos(self) -> Vec:
        adr = self.model.joint("kettle").qposadr[0]
        return self.data.qpos[adr:adr + 3].copy()

    def ee_pos(self) -> Vec:
        return self.data.site_xpos[self.ee].copy()

    def ee_quat(self) -> Vec:
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, self.data.site_xmat[self.ee])
        return q

    def _posture(self, q: Vec) -> Vec:
        """Null-space motion: drift toward the home posture, and away from joint limits within 0.4 rad."""
        zone = 0.4
        away = np.clip((self.q_low + zone - q) / zone, 0, 1) - np.clip((q - (self.q_high - zone)) / zone, 0, 1)
        return NULLSPACE_GAIN * (self.q_home - q) + LIMIT_GAIN * away

    def action(self, pos: Vec, quat: Vec, grip: float) -> Vec:
        """Joint-velocity action moving the end effector toward (pos, quat)."""
        err_p = pos - self.ee_pos()
        n = np.linalg.norm(err_p)
        if n > MAX_STEP:
            err_p *= MAX_STEP / n
        inv, dq_quat = np.zeros(4), np.zeros(4)
        mujoco.mju_negQuat(inv, self.ee_quat())
        mujoco.mju_mulQuat(dq_quat, quat, inv)
        err_r = np.zeros(3)
        mujoco.mju_quat2Vel(err_r, dq_quat, 1.0)
        n = np.linalg.norm(err_r)
        if n > MAX_TURN:
            err_r *= MAX_TURN / n
        jp, jr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jp, jr, self.ee)
        jac = np.vstack([jp[:, :7], jr[:, :7]])
        err = np.concatenate([err_p, err_r])
        q = self.data.qpos[:7]
        free = np.ones(7, bool)
        for _ in range(3):  # freeze joints that the step would push past their limits, then re-solve
            jf = jac * free
            pinv = jf.T @ np.linalg.inv(jf @ jf.T + DAMPING**2 * np.eye(6))
            dq = pinv @ err + (np.eye(7) - pinv @ jf) @ self._posture(q) * free
            blocked = ((q + dq < self.q_low) & (dq < 0)) | ((q + dq > self.q_high) & (dq > 0))
            if not blocked.any():
                break
            free &= ~blocked
        dq = np.where(free, dq, 0.0)
        # The env's servos are proportional: hold the gravity load by leading the set point.
        dq = dq + self.data.qfrc_bias[:7] / self.kp
        act = np.empty(9)
        act[:7] = dq / (2.0 * self.dt)  # the env maps action a to a joint velocity of 2a rad/s
        act[7:] = grip
        return np.clip(act, -1.0, 1.0)


@dataclass
class Phase:
    target: Target
    orient: Callable[[Scene], Vec]
    grip: float
    until: Callable[[Scene], bool] | None = None  # default: end effector within ``tol`` of target
    tol: float = 0.02
    timeout: int = 40
    min_steps: int = 0
    latch: bool = False  # fix the target where it was when the phase began (objects may move)

    def begin(self, scene: Scene) -> None:
        self._latched = self.target(scene) if self.latch else None

    def goal(self, scene: Scene) -> Vec:
        return self._latched if self.latch else self.target(scene)

    def done(self, scene: Scene, steps: int) -> bool:
        if steps >= self.timeout:
            return True
        if steps < self.min_steps:
            return False
        if self.until is not None:
            return self.until(scene)
        return bool(np.linalg.norm(scene.ee_pos() - self.goal(scene)) < self.tol)


def _fixed(quat: Vec) -> Callable[[Scene], Vec]:
    return lambda s: quat


def _hold(steps: int, grip: float) -> Phase:
    """Keep the hand where it is (e.g. while the fingers close or open)."""
    return Phase(lambda s: s.ee_pos(), lambda s: s.ee_quat(), grip, until=lambda s: False, timeout=steps)


def _at(site: str, offset: Vec) -> Target:
    return lambda s: s.site(site) + offset


# -- the seven subtasks --------------------------------------------------------------------------
# Each builder takes the scene (for the home orientation) and a jitter function j(scale) that
# draws a random 3-vector, so every demonstration grasps and pushes a little differently.

def _microwave(scene: Scene, j) -> list[Phase]:
    hinge = np.array([-1.128, 0.455, 0.0])  # door axis (vertical)
    yaw = MICROWAVE_YAW + j(0.05)[0]  # approach from the front-right: the arm keeps clear of its limits
    quat = _quat_rotate(scene.home_quat, (0, 0, 1), yaw)
    approach = _rot_z(yaw) @ np.array([0.0, 1.0, 0.0])
    grasp = 0.015 * approach + j(0.005)
    lead = 0.18

    def pull(s: Scene) -> Vec:  # a point slightly ahead of the handle along the door's arc
        h = s.site("microhandle_site")
        c = np.array([hinge[0], hinge[1], h[2]])
        return c + _rot_z(-lead) @ (h - c) + grasp

    return [
        Phase(_at("microhandle_site", -0.10 * approach + j(0.01)), _fixed(quat), OPEN, tol=0.05, timeout=25),
        Phase(_at("microhandle_site", grasp), _fixed(quat), OPEN, tol=0.015, timeout=20, latch=True),
        _hold(5, CLOSE),
        Phase(pull, _fixed(quat), CLOSE, until=lambda s: s.joint("microwave") < -0.75, timeout=50),
        _hold(4, OPEN),
        Phase(_at("microhandle_site", -0.10 * approach), _fixed(quat), OPEN, tol=0.04, timeout=15),
    ]


def _kettle(scene: Scene, j) -> list[Phase]:
    # From above, fingers on either side of the handle bar (it runs along x); lift, carry, set down.
    down = _quat_rotate(_quat_rotate(scene.home_quat, (0, 1, 0), np.pi / 2), (1, 0, 0), -np.pi / 2)
    quat = _quat_rotate(down, (0, 0, 1), j(0.1)[0])
    # The env counts the kettle done within 0.3 of (-0.23, 0.75, 1.62); the arm reaches 0.65 comfortably.
    goal = np.array([-0.24, 0.65, 1.62]) + np.array([*j(0.015)[:2], 0.0])
    grasp = j(0.01) * [2, 0.3, 0.5]
    lift = 0.10

    def carry(s: Scene) -> Vec:
        return s.ee_pos() + np.clip(goal + [0, 0, lift] - s.kettle_pos(), -0.04, 0.04)

    def lower(s: Scene) -> Vec:
        return s.ee_pos() + np.clip(goal - s.kettle_pos(), -0.03, 0.03)

    return [
        Phase(_at("kettle_site", np.array([0, 0, 0.10]) + grasp), _fixed(quat), OPEN, tol=0.02, timeout=25),
        Phase(_at("kettle_site", grasp), _fixed(quat), OPEN, tol=0.012, timeout=20, latch=True),
        _hold(5, CLOSE),
        Phase(lambda s: s.ee_pos() + [0, 0, lift], _fixed(quat), CLOSE, latch=True,
              until=lambda s: s.kettle_pos()[2] > goal[2] + lift - 0.02, timeout=15),
        Phase(carry, _fixed(quat), CLOSE,
              until=lambda s: s.kettle_pos()[1] > goal[1] - 0.08, timeout=40),
        Phase(lower, _fixed(quat), CLOSE, until=lambda s: s.kettle_pos()[2] < goal[2] + 0.01, timeout=20),
        _hold(4, OPEN),
        Phase(lambda s: s.site("kettle_site") + [0, -0.05, 0.12], _fixed(quat), OPEN, tol=0.04, timeout=15),
    ]


def _push(site: str, start: Vec, end: Vec, done: Callable[[Scene], bool], quat: Vec) -> list[Phase]:
    """Closed fingers beside a lever or handle, then push it across."""
    return [
        Phase(_at(site, start + [0, -0.08, 0]), _fixed(quat), CLOSE, tol=0.03),
        Phase(_at(site, start), _fixed(quat), CLOSE, tol=0.015, timeout=20, latch=True),
        Phase(_at(site, end), _fixed(quat), CLOSE, until=done, timeout=40),
        Phase(lambda s: s.ee_pos() + [0, -0.1, 0], _fixed(quat), CLOSE, until=lambda s: False, timeout=3),
    ]


def _light_switch(scene: Scene, j) -> list[Phase]:
    start = np.array([0.07, -0.03, 0.0]) + j(0.008)
    return _push("light_site", start, np.array([-0.10, -0.03, 0.0]),
                 lambda s: s.joint("light_switch") < -0.6, scene.home_quat)


def _slide_cabinet(scene: Scene, j) -> list[Phase]:
    start = np.array([-0.07, -0.02, 0.0]) + j(0.008) * [1, 1, 3]
    return _push("slide_site", start, np.array([0.12, -0.02, start[2]]),
                 lambda s: s.joint("slide_cabinet") > 0.25, scene.home_quat)


def _hinge_cabinet(scene: Scene, j) -> list[Phase]:
    hinge = np.array([-0.224, 0.71, 0.0])  # right door axis (vertical)
    lead, follow = 0.25, 0.3  # the hand turns with the door by 0.3 of its angle
    grasp_depth = 0.015 + j(0.004)[0]

    def approach(s: Scene) -> Vec:
        return _rot_z(follow * s.joint("right_hinge_cabinet")) @ np.array([0.0, 1.0, 0.0])

    def quat(s: Scene) -> Vec:
        return _quat_rotate(scene.home_quat, (0, 0, 1), follow * s.joint("right_hinge_cabinet"))

    def pull(s: Scene) -> Vec:
        h = s.site("hinge_site2")
        c = np.array([hinge[0], hinge[1], h[2]])
        return c + _rot_z(lead) @ (h - c) + grasp_depth * approach(s)

    offset = j(0.01) * [0.5, 0, 2]
    return [
        Phase(lambda s: s.site("hinge_site2") - 0.12 * approach(s) + offset, quat, OPEN, tol=0.03),
        Phase(lambda s: s.site("hinge_site2") + grasp_depth * approach(s) + offset, quat, OPEN,
              tol=0.015, timeout=20, latch=True),
        _hold(5, CLOSE),
        Phase(pull, quat, CLOSE, until=lambda s: s.joint("right_hinge_cabinet") > 1.35, timeout=60),
        _hold(4, OPEN),
        Phase(lambda s: s.site("hinge_site2") - 0.10 * approach(s), quat, OPEN, tol=0.04, timeout=15),
    ]


def _burner(site: str, joint: str):
    def build(scene: Scene, j) -> list[Phase]:
        grasp = np.array([0.0, -0.025, 0.0]) + j(0.004)
        turned = _quat_rotate(scene.home_quat, (0, 1, 0), 1.2 + j(0.1)[0])
        return [
            Phase(_at(site, grasp + [0, -0.1, 0]), _fixed(scene.home_quat), OPEN, tol=0.03),
            Phase(_at(site, grasp), _fixed(scene.home_quat), OPEN, tol=0.012, timeout=20, latch=True),
            _hold(5, CLOSE),
            Phase(_at(site, grasp), _fixed(turned), CLOSE, until=lambda s: s.joint(joint) < -0.8, timeout=30),
            _hold(4, OPEN),
            Phase(_at(site, [0, -0.12, 0]), _fixed(scene.home_quat), OPEN, tol=0.04, timeout=15),
        ]
    return build


CLEAR_HEIGHT = 1.98  # above the kettle's handle


def _transit(first: Phase) -> list[Phase]:
    """Rise (keeping the hand's orientation) and pass a via point above and behind the subtask's
    first waypoint, so the hand clears the counter and the kettle between subtasks."""
    def via(s: Scene) -> Vec:
        p = first.target(s)
        return np.array([p[0], min(p[1], s.ee_pos()[1], 0.3), max(p[2], CLEAR_HEIGHT)])

    rise = Phase(lambda s: np.array([*s.ee_pos()[:2], CLEAR_HEIGHT + 0.05]), _LatchedOrientation(), first.grip,
                 until=lambda s: s.ee_pos()[2] > CLEAR_HEIGHT, timeout=10, latch=True)
    return [rise, Phase(via, first.orient, first.grip, tol=0.1, timeout=10)]


class _LatchedOrientation:
    """The hand's orientation at the first call, held from then on."""

    def __init__(self):
        self.held: Vec | None = None

    def __call__(self, s: Scene) -> Vec:
        if self.held is None:
            self.held = s.ee_quat()
        return self.held


SCRIPTS: dict[str, Callable[[Scene, Callable], list[Phase]]] = {
    "microwave": _microwave,
    "kettle": _kettle,
    "light switch": _light_switch,
    "slide cabinet": _slide_cabinet,
    "hinge cabinet": _hinge_cabinet,
    "bottom burner": _burner("knob2_site", "knob_Joint_2"),
    "top burner": _burner("knob4_site", "knob_Joint_4"),
}
assert set(SCRIPTS) == set(SUBTASKS)


class ScriptedExpert:
    """Drives one environment through a sequence of subtasks; ``act`` returns None when done."""

    def __init__(self, env, sequence: Sequence[str], rng: np.random.Generator,
                 action_noise: float = 0.1, jitter: float = 1.0):
        self.scene = Scene(env)
        self.rng = rng
        self.action_noise = action_noise

        def j(scale: float) -> Vec:
            return jitter * scale * rng.uniform(-1.0, 1.0, 3)

        self.plan: list[tuple[int, Phase]] = []
        for k, name in enumerate(sequence):
            phases = SCRIPTS[name](self.scene, j)
            self.plan += [(k, phase) for phase in _transit(phases[0]) + phases]
        self.index = 0
        self.steps = 0

    @property
    def subtask(self) -> int:
        """Position in the sequence of the subtask being executed (len(sequence) when done)."""
        return self.plan[self.index][0] if self.index < len(self.plan) else (self.plan[-1][0] + 1)

    def snapshot(self) -> tuple:
        """Where the script is (phase, steps in it, every latched target and orientation), for ``restore``."""
        return (self.index, self.steps,
                [(getattr(phase, "_latched", None), getattr(phase.orient, "held", None)) for _, phase in self.plan])

    def restore(self, snap: tuple) -> None:
        self.index, self.steps, latched = snap
        for (_, phase), (target, held) in zip(self.plan, latched):
            phase._latched = target
            if isinstance(phase.orient, _LatchedOrientation):
                phase.orient.held = held

    def act(self) -> np.ndarray | None:
        if self.steps == 0 and self.index < len(self.plan):
            self.plan[self.index][1].begin(self.scene)
        while self.index < len(self.plan) and self.plan[self.index][1].done(self.scene, self.steps):
            self.index += 1
            self.steps = 0
            if self.index < len(self.plan):
                self.plan[self.index][1].begin(self.scene)
        if self.index >= len(self.plan):
            return None
        phase = self.plan[self.index][1]
        self.steps += 1
        a = self.scene.action(phase.goal(self.scene), phase.orient(self.scene), phase.grip)
        if self.action_noise:
            a = a + self.action_noise * self.rng.standard_normal(9)
        return np.clip(a, -1.0, 1.0)
