"""Lightning callbacks: rollout evaluation, latent maps, telemetry, a resumable training-time budget."""

from vjepa_wam.callbacks.latent_maps import LatentMaps
from vjepa_wam.callbacks.rollout_eval import RolloutEvaluation
from vjepa_wam.callbacks.telemetry import TrainingTelemetry
from vjepa_wam.callbacks.time_budget import TimeBudget

__all__ = ["LatentMaps", "RolloutEvaluation", "TimeBudget", "TrainingTelemetry"]
