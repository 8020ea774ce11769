"""One LightningModule per training stage (encoder pretraining, predictor pretraining, world-action training)."""

from vjepa_wam.modules.encoder_pretraining import EncoderPretraining
from vjepa_wam.modules.predictor_pretraining import PredictorPretraining
from vjepa_wam.modules.world_action_training import WorldActionTraining

__all__ = ["EncoderPretraining", "PredictorPretraining", "WorldActionTraining"]
