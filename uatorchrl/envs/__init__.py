"""ManiSkill3 tasks as TorchRL keyframe environments."""
