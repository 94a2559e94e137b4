"""TensorDict modules of the uncertainty-aware policy: temperature scaling and action selection.

Examples:
    >>> from uatorchrl.modules import TemperatureScaler, UncertaintyAwareSelector
    >>> selector = UncertaintyAwareSelector(method="exact", tau=5.0)
    >>> selector.in_keys[0], selector.out_keys[0]
    (('scaled_logits', 'translation'), ('action_index', 'translation'))
"""

from uatorchrl.modules.selector import SelectorOutput, UncertaintyAwareSelector, select_voxel
from uatorchrl.modules.temperature import TemperatureScaler

__all__ = ["SelectorOutput", "TemperatureScaler", "UncertaintyAwareSelector", "select_voxel"]
