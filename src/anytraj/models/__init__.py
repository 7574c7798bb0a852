"""The track transformer: its configuration and model, its trainer (training_track_transformer.py), its held-out
evaluation (evaluation_track_transformer.py) and its latency bench (bench.py). ATM's plug-in makes it a benchmark
stage (policies/atm/stage.py). The model registers with the checkpoint registry on import."""

from anytraj.models.configuration_track_transformer import TrackTransformerConfig
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.training.checkpoint import register_model

TRACK_TRANSFORMER_TYPE = "track_transformer"
register_model(TRACK_TRANSFORMER_TYPE, TrackTransformerConfig, TrackTransformer)

__all__ = ["TRACK_TRANSFORMER_TYPE", "TrackTransformer", "TrackTransformerConfig"]
