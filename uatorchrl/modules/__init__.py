"""TensorDict modules of the policy: voxelizer, actor, temperature scaling, selection, decoder,
and the episode-success predictor that can run beside them.

Examples:
    >>> from uatorchrl.modules import TemperatureScaler, UncertaintyAwareSelector
    >>> selector = UncertaintyAwareSelector(method="exact", tau=5.0)
    >>> selector.in_keys[0], selector.out_keys[0]
    (('scaled_logits', 'translation'), ('action_index', 'translation'))
"""

from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig
from uatorchrl.modules.decoder import KeyframeActionDecoder, decode_action, encode_action
from uatorchrl.modules.ensemble_signals import EnsembleSignals
from uatorchrl.modules.instruction import WordEmbeddingEncoder
from uatorchrl.modules.per_task_selector import PerTaskSelector
from uatorchrl.modules.selector import SelectorOutput, UncertaintyAwareSelector, select_voxel
from uatorchrl.modules.success_predictor import (
    SuccessModel,
    SuccessPredictor,
    fit_success_predictor,
    load_success_model,
    save_success_model,
)
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.modules.tta_signals import TTASignals
from uatorchrl.modules.voxelizer import Voxelizer, voxelize

__all__ = [
    "EnsembleSignals",
    "KeyframeActionDecoder",
    "PerTaskSelector",
    "SelectorOutput",
    "SuccessModel",
    "SuccessPredictor",
    "TTASignals",
    "TemperatureScaler",
    "UncertaintyAwareSelector",
    "VoxelActor",
    "VoxelActorConfig",
    "Voxelizer",
    "WordEmbeddingEncoder",
    "decode_action",
    "encode_action",
    "fit_success_predictor",
    "load_success_model",
    "save_success_model",
    "select_voxel",
    "voxelize",
]
