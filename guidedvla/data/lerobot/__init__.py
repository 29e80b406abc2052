"""LeRobot v3.0 datasets on disk: `layout` (paths, info.json features, file numbering), `reader`
(LeRobotV3Dataset and the metadata readers), `writer` (LeRobotV3Writer, atomic and resumable) and `stats`."""

from guidedvla.data.lerobot.layout import is_depth_feature, normalise_features
from guidedvla.data.lerobot.reader import (
    LeRobotV3Dataset,
    check_episode_count,
    decode_video,
    read_episode_rows,
    read_info,
    read_tasks,
)
from guidedvla.data.lerobot.reader_v21 import LeRobotV21Dataset
from guidedvla.data.lerobot.stats import aggregate_stats, feature_stats
from guidedvla.data.lerobot.writer import LeRobotV3Writer

__all__ = [
    "LeRobotV21Dataset",
    "LeRobotV3Dataset",
    "LeRobotV3Writer",
    "aggregate_stats",
    "check_episode_count",
    "decode_video",
    "feature_stats",
    "is_depth_feature",
    "normalise_features",
    "read_episode_rows",
    "read_info",
    "read_tasks",
]
