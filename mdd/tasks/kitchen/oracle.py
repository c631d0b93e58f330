"""Oracle policies for Kitchen: the scripted demonstrator's own view of where to go next.

Each is a policy for ``KitchenTask.run_episodes`` that also sees the environments (``start``):
- ``demonstrator``: the demonstrator's action itself, noise-free: the ceiling of the protocol;
- ``oracle plans``: an inverse dynamics (any ``act_toward(obs, target)``) acting toward the state
  the demonstrator reaches ``k`` steps ahead of the current one. That state is found by copying
  the simulator state, rolling the demonstrator ``k`` steps, reading the observation and restoring
  everything (physics, the servo's previous observation, the observation-noise generator and the
  script's own place), so the episode itself is untouched. With it a planner's job is done
  perfectly: what is left is the inverse dynamics, the action path and the protocol.
"""

from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np

from mdd.tasks.kitchen.expert import ScriptedExpert

ActToward = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (obs (n, 59), target (n, 59)) -> actions (n, 9)


class Lookahead:
    """One environment's demonstrator for the evaluation's targets, and where it would be ``k`` steps on."""

    def __init__(self, env, targets, seed: int = 0):
        self.env = env.unwrapped
        self.robot = self.env.robot_env
        self.model, self.data = self.env.model, self.env.data
        self.expert = ScriptedExpert(env, list(targets), np.random.default_rng(seed), action_noise=0.0)
        # The whole of MjData, derived quantities included: after mj_step they describe the state
        # before the step, and the demonstrator reads them, so a restored mj_forward would change its path.
        self._saved = mujoco.MjData(self.model)

    def action(self) -> np.ndarray:
        """The demonstrator's action now (its script advances); zeros once its script is done."""
        act = self.expert.act()
        return np.zeros(9) if act is None else act

    def ahead(self, k: int) -> np.ndarray:
        """The observation the demonstrator reaches in ``k`` steps from here (fewer if its script ends)."""
        mujoco.mj_copyData(self._saved, self.model, self.data)
        last_qpos = self.robot._last_robot_qpos.copy()
        noise = self.robot.np_random.bit_generator.state
        script = self.expert.snapshot()
        obs = None
        for _ in range(k):
            act = self.expert.act()
            if act is None:
                break
            obs = self.env._get_obs(self.robot.step(act)[0])["observation"]
        if obs is None:
            obs = self.env._get_obs(self.robot._get_obs())["observation"]
        mujoco.mj_copyData(self.data, self.model, self._saved)
        self.robot._last_robot_qpos = last_qpos
        self.robot.np_random.bit_generator.state = noise
        self.expert.restore(script)
        return obs


class DemonstratorPolicy:
    """The noise-free demonstrator acting in the evaluation's environments."""

    def __init__(self, targets):
        self.targets, self.lookaheads = targets, []

    def start(self, envs) -> None:
        self.lookaheads = [Lookahead(env, self.targets) for env in envs]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([la.action() for la in self.lookaheads])


class OraclePlanPolicy:
    """``act_toward`` acting toward the state the demonstrator reaches ``k`` steps ahead."""

    def __init__(self, act_toward: ActToward, k: int, targets):
        self.act_toward, self.k, self.targets, self.lookaheads = act_toward, k, targets, []

    def start(self, envs) -> None:
        self.lookaheads = [Lookahead(env, self.targets) for env in envs]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        target = np.stack([la.ahead(self.k) for la in self.lookaheads])
        for la in self.lookaheads:  # the script takes this step as the episode does
            la.action()
        return self.act_toward(obs, target)
