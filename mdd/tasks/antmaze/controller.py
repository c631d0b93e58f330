"""The ant's low-level goal-reaching controller: trained with SAC, shipped as actor weights only.

D4RL drove its AntMaze ant with a SAC policy that walks toward a nearby waypoint. This module
trains the same kind of policy with stable-baselines3 on the open AntMaze arena (same ant
model and physics as the mazes): every episode chases a sequence of waypoints 2-4 units away,
the reward is the progress toward the current one, a bonus for staying upright and one on
arrival, and a fall ends the episode. SAC rather than PPO because it is far more
sample-efficient on Ant, which matters on 2 CPU cores where minutes are dear.

    python -m mdd.tasks.antmaze.controller train --steps 800000 --out runs/ant-controller [--resume]
    python -m mdd.tasks.antmaze.controller export runs/ant-controller     # -> controller.pt here
    python -m mdd.tasks.antmaze.controller evaluate [--episodes 100]

Data generation needs only ``controller.pt`` (the actor's weights, a few hundred kB) and torch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

WEIGHTS = Path(__file__).with_name("controller.pt")
TRAIN_ENV = "AntMaze_Open-v4"
ARRIVAL_RADIUS = 0.5  # D4RL AntMaze's success radius
WAYPOINT_RANGE = (2.0, 4.0)
ARENA = (9.0, 5.0)  # |x|, |y| inside the open arena's walls, with a margin
FALLEN_Z = 0.3  # torso height below which the ant has fallen or flipped
ALIVE_BONUS = 0.5
TRAIN_EPISODE_STEPS = 500
EVAL_BUDGET = 250  # steps to reach one waypoint when the controller is evaluated
SEED = 0
HIDDEN = (256, 256)


def heading(proprio: np.ndarray) -> np.ndarray:
    """The torso's yaw from its quaternion (proprio[..., 1:5] = w, x, y, z)."""
    w, x, y, z = (proprio[..., k] for k in range(1, 5))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def controller_obs(proprio: np.ndarray, xy: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
    """What the controller sees: the 27 proprioceptive values and the vector to its waypoint in
    the torso's frame (turned by the heading: the policy need not learn the rotation itself)."""
    yaw = heading(proprio)
    d = waypoint - xy
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
    return np.concatenate([proprio, local], axis=-1).astype(np.float32)


class WaypointAnt(gym.Env):
    """The open-arena ant chasing random waypoints 2-4 units away."""

    metadata = {"render_modes": []}

    def __init__(self, episode_steps: int = TRAIN_EPISODE_STEPS):
        from mdd.tasks.base import make_maze_env

        with warnings.catch_warnings():  # -v4 on purpose: the mazes' D4RL-like observation
            warnings.simplefilter("ignore", DeprecationWarning)
            self.env = make_maze_env(TRAIN_ENV, continuing_task=True, reset_target=False,
                                     max_episode_steps=episode_steps + 1).unwrapped
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (29,), np.float32)
        self.action_space = self.env.action_space
        self.episode_steps = episode_steps

    def _xy(self) -> np.ndarray:
        return self.env.ant_env.data.qpos[:2].copy()

    def _new_waypoint(self) -> None:
        xy = self._xy()
        for _ in range(100):
            r = self.np_random.uniform(*WAYPOINT_RANGE)
            a = self.np_random.uniform(-np.pi, np.pi)
            wp = xy + r * np.array([np.cos(a), np.sin(a)])
            if abs(wp[0]) < ARENA[0] and abs(wp[1]) < ARENA[1]:
                break
        self.waypoint = wp
        self.dist = float(np.linalg.norm(wp - xy))

    def _obs(self, proprio: np.ndarray) -> np.ndarray:
        self.proprio = proprio
        return controller_obs(proprio, self._xy(), self.waypoint)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        obs, _ = self.env.reset(seed=int(self.np_random.integers(2**31)))
        self._new_waypoint()
        self.t = 0
        self.arrivals = 0
        return self._obs(obs["observation"]), {}

    def step(self, action):
        obs, _, _, _, _ = self.env.step(action)
        self.t += 1
        dist = float(np.linalg.norm(self.waypoint - self._xy()))
        # Progress toward the waypoint, a bonus for staying upright (without it, ending the episode
        # by falling beats paying control costs early in training), a small control cost.
        reward = 10.0 * (self.dist - dist) + ALIVE_BONUS - 0.05 * float(np.square(action).sum())
        self.dist = dist
        arrived = dist < ARRIVAL_RADIUS
        if arrived:
            reward += 10.0
            self.arrivals += 1
            self._new_waypoint()
        fallen = self.env.ant_env.data.qpos[2] < FALLEN_Z
        if fallen:
            reward -= 10.0
        info = {"arrived": arrived, "arrivals": self.arrivals}
        return self._obs(obs["observation"]), reward, bool(fallen), self.t >= self.episode_steps, info


class Actor(nn.Module):
    """SAC's deterministic action: tanh of the Gaussian mean (the layout of SB3's actor)."""

    def __init__(self, obs_dim: int = 29, act_dim: int = 8, hidden=HIDDEN):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.latent_pi = nn.Sequential(*layers)
        self.mu = nn.Linear(d, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mu(self.latent_pi(obs)))


class Controller:
    """Loads ``controller.pt``; maps (proprio, xy, waypoint) batches to actions."""

    def __init__(self, path: Path = WEIGHTS):
        if not path.exists():
            from mdd.errors import MddError

            raise MddError(f"no ant controller weights at {path}: train and export them "
                           "(python -m mdd.tasks.antmaze.controller train / export)")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        self.meta = json.loads(blob["meta"])
        self.actor = Actor(hidden=tuple(self.meta["hidden"]))
        self.actor.load_state_dict(blob["actor"])
        self.actor.eval()

    @torch.no_grad()
    def __call__(self, proprio: np.ndarray, xy: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(controller_obs(proprio, xy, waypoint))
        return self.actor(obs).numpy().astype(np.float64)


# -- the training script ---------------------------------------------------------------------
def _make_vec(n: int, seed: int):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(WaypointAnt, n_envs=n, seed=seed)


class _Checkpoint:
    def __init__(self, out: Path, every: int):
        self.out, self.every, self.next = out, every, None

    def __call__(self, model, final: bool = False) -> None:
        tmp = self.out / "model.partial.zip"
        model.save(tmp)
        os.replace(tmp, self.out / "model.zip")
        model.save_replay_buffer(self.out / "replay.partial.pkl")
        os.replace(self.out / "replay.partial.pkl", self.out / "replay.pkl")
        (self.out / "progress.json").write_text(json.dumps({"steps": int(model.num_timesteps), "final": final}))


def train(steps: int, out: Path, resume: bool, envs: int = 4, threads: int = 2, every: int = 25_000,
          learning_starts: int = 10_000) -> None:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = _Checkpoint(out, every)
    vec = _make_vec(envs, SEED)
    if resume and (out / "model.zip").exists():
        model = SAC.load(out / "model.zip", env=vec, device="cpu")
        model.load_replay_buffer(out / "replay.pkl")
        print(f"resumed at {model.num_timesteps} steps", flush=True)
    else:
        model = SAC("MlpPolicy", vec, seed=SEED, device="cpu", batch_size=256, learning_rate=3e-4,
                    buffer_size=1_000_000, learning_starts=learning_starts, train_freq=1, gradient_steps=1,
                    policy_kwargs={"net_arch": list(HIDDEN)}, verbose=0)
    (out / "command.json").write_text(json.dumps({"argv": sys.argv, "seed": SEED, "envs": envs,
                                                  "hidden": HIDDEN, "env": TRAIN_ENV}))

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.start, self.last = time.time(), model.num_timesteps
            self.arrivals, self.episodes = 0, 0

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done:
                    self.episodes += 1
                    self.arrivals += info["arrivals"]
            if self.num_timesteps - self.last >= every:
                self.last = self.num_timesteps
                rate = self.arrivals / max(self.episodes, 1)
                print(f"{self.num_timesteps} steps, {time.time() - self.start:.0f} s, "
                      f"{rate:.2f} waypoints per {TRAIN_EPISODE_STEPS}-step episode", flush=True)
                self.arrivals = self.episodes = 0
                ckpt(model)
            return True

    remaining = steps - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Progress(), reset_num_timesteps=False)
    ckpt(model, final=True)


def export(run: Path, dest: Path = WEIGHTS) -> None:
    from stable_baselines3 import SAC

    model = SAC.load(run / "model.zip", device="cpu")
    actor = model.policy.actor
    state = {f"latent_pi.{k}": v for k, v in actor.latent_pi.state_dict().items()}
    state |= {f"mu.{k}": v for k, v in actor.mu.state_dict().items()}
    meta = json.loads((run / "command.json").read_text()) | {"steps": int(model.num_timesteps),
                                                             "hidden": list(HIDDEN)}
    tmp = dest.with_suffix(".partial")
    torch.save({"actor": state, "meta": json.dumps(meta)}, tmp)
    os.replace(tmp, dest)
    print(f"exported the actor after {model.num_timesteps} steps to {dest} ({dest.stat().st_size // 1024} kB)")


def waypoint_success(episodes: int = 100, seed: int = 12345, controller: Controller | None = None) -> float:
    """Fraction of waypoints 2-4 units away reached within EVAL_BUDGET steps (deterministic actor)."""
    controller = controller or Controller()
    env = WaypointAnt(episode_steps=EVAL_BUDGET)
    hits = 0
    for i in range(episodes):
        env.reset(seed=seed + i)
        for _ in range(EVAL_BUDGET):
            act = controller(env.proprio, env._xy(), env.waypoint)
            _, _, fallen, _, info = env.step(act)
            if info["arrived"] or fallen:
                hits += bool(info["arrived"])
                break
    return hits / episodes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mdd.tasks.antmaze.controller")
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--steps", type=int, default=800_000)
    t.add_argument("--out", type=Path, default=Path("runs/ant-controller"))
    t.add_argument("--resume", action="store_true")
    t.add_argument("--envs", type=int, default=4)
    t.add_argument("--threads", type=int, default=2)
    e = sub.add_parser("export")
    e.add_argument("run", type=Path)
    v = sub.add_parser("evaluate")
    v.add_argument("--episodes", type=int, default=100)
    args = p.parse_args(argv)
    if args.command == "train":
        train(args.steps, args.out, args.resume, args.envs, args.threads)
    elif args.command == "export":
        export(args.run)
    else:
        print(f"waypoint success: {waypoint_success(args.episodes):.3f} "
              f"({args.episodes} waypoints, {WAYPOINT_RANGE[0]:.0f}-{WAYPOINT_RANGE[1]:.0f} units, {EVAL_BUDGET} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
