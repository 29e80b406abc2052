"""LeRobot v3.0 datasets (read and write) and the factor annotation that turns them into training batches."""

from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV3Writer

__all__ = ["LeRobotV3Dataset", "LeRobotV3Writer"]
