"""TensorDict modules of the policy: voxelizer, actor, temperature scaling, selection, decoder.

Examples:
    >>> from uatorchrl.modules import TemperatureScaler, UncertaintyAwareSelector
    >>> selector = UncertaintyAwareSelector(method="exact", tau=5.0)
    >>> selector.in_keys[0], selector.out_keys[0]
    (('scaled_logits', 'translation'), ('action_index', 'translation'))
"""

from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig
from uatorchrl.modules.decoder import KeyframeActionDecoder, decode_action, encode_action
from uatorchrl.modules.instruction import WordEmbeddingEncoder
from uatorchrl.modules.selector import SelectorOutput, UncertaintyAwareSelector, select_voxel
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.modules.voxelizer import Voxelizer, voxelize

__all__ = [
    "KeyframeActionDecoder",
    "SelectorOutput",
    "TemperatureScaler",
    "UncertaintyAwareSelector",
    "VoxelActor",
    "VoxelActorConfig",
    "Voxelizer",
    "WordEmbeddingEncoder",
    "decode_action",
    "encode_action",
    "select_voxel",
    "voxelize",
]
