"""Networks: the DiT planner, the horizon critic and the diffusion inverse dynamics model."""

from mdd.models.critic import HorizonCritic
from mdd.models.dit import DiTPlanner
from mdd.models.inverse_dynamics import InverseDynamicsMLP, InverseDynamicsRegressor

__all__ = ["DiTPlanner", "HorizonCritic", "InverseDynamicsMLP", "InverseDynamicsRegressor"]
