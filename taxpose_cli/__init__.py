"""taxpose: learn task-specific cross-poses (TAX-Pose, CoRL 2022) from a few demonstrations."""

__version__ = "0.1.0"

# Bumped whenever the checkpoint layout or the network's parameter names change;
# a checkpoint written under another version is refused with a clear message.
CHECKPOINT_FORMAT = 1
