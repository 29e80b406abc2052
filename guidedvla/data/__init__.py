"""LeRobot datasets: `open_dataset` (v3.0 or v2.1 under canonical feature names, the one way to read one), the v3.0
reader and writer, and the factor annotation that turns them into training batches."""

from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV3Writer
from guidedvla.data.open import Dataset, open_dataset

__all__ = ["Dataset", "LeRobotV3Dataset", "LeRobotV3Writer", "open_dataset"]
