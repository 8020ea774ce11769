"""One LightningModule per training stage of the recipe (predictor pretraining, world-action training)."""

from vjepa_wam.modules.predictor_pretraining import PredictorPretraining
from vjepa_wam.modules.world_action_training import WorldActionTraining

__all__ = ["PredictorPretraining", "WorldActionTraining"]
