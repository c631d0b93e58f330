"""Typed configuration with named profiles.

A run's configuration is built in layers: the dataclass defaults, then a profile (a named set
of dotted overrides), then the task's own adjustments for that profile (e.g. AntMaze's deeper
DiT), then the user's ``--set section.key=value`` overrides.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, get_type_hints

from mdd import device
from mdd.errors import ConfigError

PRECISIONS = ("auto", "fp32", "bf16")
GEMM_LIBRARIES = ("timed", "mkl", "onednn")  # plan.gemm (mdd.cpu_gemm)
SOLVERS = ("ddim", "dpm++2m")
FREEZE = ("auto", "on", "off")
TIME_EMBEDDINGS = ("dv", "index", "offset")
INVDYN_KINDS = ("diffusion", "regression")


@dataclass
class PlannerConfig:
    d_model: int = 256
    depth: int = 2
    cond_dim: int = 128  # width of the noise-level (condition) embedding
    # Token positions: "dv" (the index, embedded as DV's code does: one surviving frequency),
    # "index" (the index, full sinusoid) or "offset" (each token's real time offset, full sinusoid).
    time_embedding: str = "dv"
    # What a plan's tokens are: "state" (DV: each standardized state) or "displacement" (token 0 the
    # standardized state, token k the move s_{t+o_k} - s_t standardized per token: a 4-step Kitchen
    # move is 0.2-0.3 of a joint's std, which the state target must copy to better than that).
    target: str = "state"
    lr: float = 2e-4
    ema: float = 0.9999


@dataclass
class CriticConfig:
    d_model: int = 256
    depth: int = 2
    lr: float = 3e-4
    # DV trains its critic on a cosine schedule over the planner's steps and scores with the
    # 200k-step checkpoint: the critic takes ``steps`` gradient steps (0 = every step), then stays.
    steps: int = 200_000
    lr_schedule: str = "cosine"  # "cosine" over train.steps (DV), or "constant"


@dataclass
class InvDynConfig:
    # "diffusion" (DV: a DDPM over the action) or "regression" (an MLP from (s_t, s_{t+K_1}) straight to
    # a_t, trained by MSE, as DiffuserLite's; learns from far fewer samples, reports/kitchen.md).
    kind: str = "diffusion"
    hidden: int = 256
    layers: int = 3
    emb_dim: int = 64
    steps: int = 10  # DDPM noise levels
    sampling_steps: int = 10  # DDPM steps when acting (DV: 10)
    temperature: float = 0.5  # scales the initial noise only (DV)
    lr: float = 3e-4
    ema: float = 0.995
    # At small budgets the inverse dynamics can be the weaker half of the policy (kitchen-partial,
    # 10k steps at DV's 1:1: sampled-action MSE 0.11 given the true next state, 0.03 with 4
    # updates of 256 per step, for 42% more time per step, measured by mdd-eval --diagnose).
    batch_size: int = 0  # 0 = train.batch_size (DV: the same batch)
    updates_per_step: int = 1  # inverse dynamics updates per training step (DV: 1)


@dataclass
class BCConfig:
    """The behaviour-cloning floor (``mdd-train --method bc``): an MLP from state to action."""

    hidden: int = 256
    layers: int = 3  # hidden layers
    steps: int = 20_000
    batch_size: int = 256
    lr: float = 1e-3


@dataclass
class TrainConfig:
    steps: int = 1_000_000
    batch_size: int = 128
    seed: int = 0
    threads: int = 0  # torch intra-op threads; 0 leaves torch's default
    device: str = "auto"  # auto (CUDA when torch sees a GPU, else CPU), cpu, cuda or cuda:N (mdd.device)
    gpus: float = 0.0  # GPU share of one sweep trial, training and evaluation (Ray resources; 0 = 1 on CUDA)
    precision: str = "auto"  # "auto" (bf16 on AMX/AVX-512-bf16 CPUs and CUDA, else fp32), "fp32", "bf16"
    compile: bool = True  # torch.compile the networks (falls back to eager where inductor cannot build)
    keep_freed_memory: bool = True  # glibc keeps freed heap pages for the next step (accel.keep_freed_memory)
    log_every: int = 1000  # steps between logged losses (sent to MLflow before each checkpoint, or after 10 s)
    checkpoint_every: int = 50_000


@dataclass
class PlanConfig:
    candidates: int = 50  # MCSS candidate plans per environment
    sampling_steps: int = 20  # DDIM steps
    temperature: float = 1.0
    num_envs: int = 50  # environments stepped in parallel during evaluation
    solver: str = "ddim"  # reverse process: "ddim" (DV) or "dpm++2m" (DPM-Solver++ 2M, fewer steps)
    clip: bool = False  # keep each step's clean estimate inside the data's normalized range (DV: off)
    precision: str = "auto"  # as train.precision; checkpoints are fp32 and evaluate in either
    compile: bool = True  # torch.compile the eval networks
    # CPU: fold the weights into the eval graphs. Frozen graphs recompile in every evaluation (about 9 s
    # a quick-profile evaluation here, 20 s cold); unfrozen ones take the weights as inputs and compile once
    # per process and shape, which a sweep worker reuses. auto = frozen where autotune is on (its GEMM
    # templates need frozen weights); on Zen 3 fp32 without autotune both decide equally fast.
    freeze: str = "auto"  # "auto", "on" or "off"
    autotune: bool = True  # CPU, frozen graphs: autotune inductor's GEMM templates (faster decisions, longer compile)
    gemm: str = "timed"  # CPU fp32 frozen Linears: "timed" (MKL or oneDNN, faster per shape), "mkl", "onednn"
    keep_freed_memory: bool = True  # as train.keep_freed_memory, for an evaluating process


@dataclass
class DataConfig:
    size: int = 0  # size of a generated default dataset; 0 = the task's default (D4RL-like)
    state: str = ""  # the task's state view the planner sees ("" = the task's default; Kitchen: positions, full)


@dataclass
class EvalConfig:
    episodes: int = 150  # final evaluation episodes per task (mdd-eval's default, a sweep's final rung): Table 1's seeds
    rung_episodes: int = 5  # episodes at a sweep's intermediate (pruning) evaluations


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    invdyn: InvDynConfig = field(default_factory=InvDynConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        return {f"{s}.{k}": v for s, sec in self.to_dict().items() for k, v in sec.items()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def on_device(self, spec: str | None = None) -> "Config":
        """A copy whose ``train.device`` is resolved on this machine (``spec``, else its own)."""
        cfg = Config.from_dict(self.to_dict())
        cfg.train.device = device.resolve(spec or self.train.device)
        return cfg

    @classmethod
    def from_dict(cls, data: dict[str, dict[str, Any]]) -> "Config":
        cfg = cls()
        apply_overrides(cfg, {f"{s}.{k}": v for s, sec in data.items() for k, v in sec.items()})
        return cfg


# A profile is only overrides: the defaults above are DV's published settings ("paper").
PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        # DV's integer-truncated token positions ("dv") plateau at this budget (maze2d-umaze: 57 at
        # 2k, 5k and 10k steps, the plans jump to a far state at token 1); the full sinusoid
        # reaches 90 at 2k steps (reports/README.md, the learning curve).
        "planner.time_embedding": "index",
        "planner.d_model": 128,
        "planner.lr": 3e-4,
        "planner.ema": 0.999,
        "critic.d_model": 128,
        "invdyn.hidden": 256,
        "train.steps": 10000,
        "train.batch_size": 64,
        "train.threads": 2,
        "train.log_every": 200,
        "train.checkpoint_every": 1000,
        "plan.candidates": 16,
        "plan.sampling_steps": 10,
        "plan.num_envs": 20,
        # Frozen graphs recompile in every evaluating process (inductor does not cache them), and
        # autotuning's GEMM templates cost 53 s of a cold 20-episode kitchen evaluation (183 s
        # against 130) and 23 s of a warm one, for 5% faster decisions (benchmarks/RESULTS.md)
        "plan.autotune": False,
        "eval.episodes": 20,
    },
    # The quickstart: the cpu profile's networks for 1,500 steps on a 100k-step dataset, one thread
    # per run so two sweep workers share 2 cores; 4-10 minutes on 2 cores, and it learns (README).
    "quick": {
        "planner.time_embedding": "index",
        "data.size": 100_000,
        "planner.d_model": 128,
        "planner.lr": 3e-4,
        "planner.ema": 0.999,
        "critic.d_model": 128,
        "train.steps": 1500,
        "train.batch_size": 64,
        "train.threads": 1,
        "train.log_every": 100,
        "train.checkpoint_every": 500,
        "plan.candidates": 16,
        "plan.sampling_steps": 10,
        "plan.num_envs": 10,
        # GEMM autotuning costs more compile time (about 1.5 min cold) than it saves in 10 episodes
        "plan.autotune": False,
        "eval.episodes": 10,
        "eval.rung_episodes": 5,
    },
    "smoke": {
        "data.size": 20_000,
        "planner.d_model": 32,
        "planner.depth": 1,
        "planner.cond_dim": 16,
        "planner.ema": 0.9,
        "critic.d_model": 32,
        "critic.depth": 1,
        "invdyn.hidden": 32,
        "invdyn.emb_dim": 16,
        "invdyn.steps": 4,
        "bc.hidden": 32,
        "bc.steps": 50,
        "bc.batch_size": 32,
        "invdyn.sampling_steps": 4,
        "train.steps": 20,
        "train.batch_size": 16,
        "train.threads": 1,
        "train.compile": False,  # tests stay fast; test_accel covers the compiled path
        "train.log_every": 5,
        "train.checkpoint_every": 10,
        "plan.candidates": 4,
        "plan.sampling_steps": 3,
        "plan.num_envs": 4,
        "plan.compile": False,
        "eval.episodes": 2,
        "eval.rung_episodes": 1,
    },
}


def _coerce(key: str, value: Any, typ: type) -> Any:
    if isinstance(value, str):
        text = value.strip()
        try:
            if typ is bool:
                if text.lower() in {"1", "true", "yes", "on"}:
                    return True
                if text.lower() in {"0", "false", "no", "off"}:
                    return False
                raise ValueError
            if typ is int:
                try:
                    return int(text)
                except ValueError:
                    number = float(text)  # accepts 1e6
                    if not number.is_integer():
                        raise
                    return int(number)
            if typ is float:
                return float(text)
            return text
        except ValueError:
            raise ConfigError(f"config value {key}={value!r} is not a valid {typ.__name__}") from None
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
        raise ConfigError(f"config value {key}={value!r} is not a valid {typ.__name__}")
    return value


def apply_overrides(cfg: Config, overrides: dict[str, Any]) -> Config:
    for key, value in overrides.items():
        section_name, _, name = key.partition(".")
        section = getattr(cfg, section_name, None)
        if not dataclasses.is_dataclass(section) or not name:
            sections = ", ".join(f.name for f in dataclasses.fields(cfg))
            raise ConfigError(f"unknown config key {key!r}: sections are {sections}")
        hints = get_type_hints(type(section))
        if name not in hints:
            known = ", ".join(hints)
            raise ConfigError(f"unknown config key {key!r}: {section_name} has {known}")
        setattr(section, name, _coerce(key, value, hints[name]))
    _check(cfg)
    return cfg


def _check(cfg: Config) -> None:
    positive = {
        "planner.d_model": cfg.planner.d_model, "planner.depth": cfg.planner.depth,
        "critic.d_model": cfg.critic.d_model, "critic.depth": cfg.critic.depth,
        "invdyn.hidden": cfg.invdyn.hidden, "invdyn.steps": cfg.invdyn.steps,
        "invdyn.updates_per_step": cfg.invdyn.updates_per_step,
        "train.steps": cfg.train.steps, "train.batch_size": cfg.train.batch_size,
        "bc.hidden": cfg.bc.hidden, "bc.layers": cfg.bc.layers, "bc.steps": cfg.bc.steps,
        "bc.batch_size": cfg.bc.batch_size,
        "plan.candidates": cfg.plan.candidates, "plan.sampling_steps": cfg.plan.sampling_steps,
        "plan.num_envs": cfg.plan.num_envs,
        "eval.episodes": cfg.eval.episodes, "eval.rung_episodes": cfg.eval.rung_episodes,
        "train.log_every": cfg.train.log_every, "train.checkpoint_every": cfg.train.checkpoint_every,
    }
    if cfg.data.size < 0:
        raise ConfigError(f"config value data.size={cfg.data.size} must be >= 0")
    for key, value in positive.items():
        if value < 1:
            raise ConfigError(f"config value {key}={value} must be >= 1")
    for key, d in {"planner.d_model": cfg.planner.d_model, "critic.d_model": cfg.critic.d_model}.items():
        if d % 32:
            raise ConfigError(f"config value {key}={d} must be a multiple of 32 (heads = d_model/64)")
    choices = {"train.precision": (cfg.train.precision, PRECISIONS), "plan.precision": (cfg.plan.precision, PRECISIONS),
               "plan.solver": (cfg.plan.solver, SOLVERS), "plan.gemm": (cfg.plan.gemm, GEMM_LIBRARIES),
               "plan.freeze": (cfg.plan.freeze, FREEZE), "invdyn.kind": (cfg.invdyn.kind, INVDYN_KINDS),
               "critic.lr_schedule": (cfg.critic.lr_schedule, ("constant", "cosine"))}
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ConfigError(f"config value {key}={value!r}: use one of {', '.join(allowed)}")
    if cfg.invdyn.batch_size < 0:
        raise ConfigError(f"config value invdyn.batch_size={cfg.invdyn.batch_size} must be >= 0 (0 = train.batch_size)")
    if cfg.critic.steps < 0:
        raise ConfigError(f"config value critic.steps={cfg.critic.steps} must be >= 0 (0 = every step)")
    if not 1 <= cfg.invdyn.sampling_steps <= cfg.invdyn.steps:
        raise ConfigError(f"config value invdyn.sampling_steps={cfg.invdyn.sampling_steps} must be in 1..invdyn.steps")
    device.check(cfg.train.device)
    if cfg.train.gpus < 0:
        raise ConfigError(f"config value train.gpus={cfg.train.gpus} must be >= 0")
    if cfg.planner.target not in ("state", "displacement"):
        raise ConfigError(f"config value planner.target={cfg.planner.target!r}: use one of state, displacement")
    if cfg.planner.time_embedding not in TIME_EMBEDDINGS:
        raise ConfigError(f"config value planner.time_embedding={cfg.planner.time_embedding!r}: "
                          f"use one of {', '.join(TIME_EMBEDDINGS)}")
    for key, v in {"planner.ema": cfg.planner.ema, "invdyn.ema": cfg.invdyn.ema}.items():
        if not 0.0 <= v < 1.0:
            raise ConfigError(f"config value {key}={v} must be in [0, 1)")


def parse_set_args(items: list[str] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        out[key.strip()] = value
    return out


def resolve(profile: str, task_overrides: dict[str, Any] | None = None,
            overrides: dict[str, Any] | None = None) -> Config:
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")
    cfg = Config()
    apply_overrides(cfg, PROFILES[profile])
    apply_overrides(cfg, task_overrides or {})
    apply_overrides(cfg, overrides or {})
    return cfg
