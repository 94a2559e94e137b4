"""uatorchrl: uncertainty-aware deployment of pre-trained voxel policies with TorchRL."""

__version__ = "0.1.0"
