"""Episodes, feature sets, the published-dataset loader, the own store and splits.

This package imports nothing else of the project.
"""

from hapticpose.data.episode import END_REASONS, FEATURE_NAMES, POSE_NAMES, Episode, wrap_angle
from hapticpose.data.errors import (
    DatasetError,
    OutputPathError,
    OutputWriteError,
    UnsafePickleError,
)
from hapticpose.data.features import FEATURE_SETS, FeatureSet, feature_set
from hapticpose.data.loader import (
    DEFAULT_DATA_DIR,
    BadFilesError,
    LoadResult,
    find_episode_files,
    load_episodes,
    skipped_files,
    summarize,
)
from hapticpose.data.outputs import check_output, check_outputs
from hapticpose.data.published import read_published_file, restricted_loads
from hapticpose.data.splits import ROLES, SplitConfig, split_episodes
from hapticpose.data.store import EpisodeStore, read_episode_file, write_episode_file

__all__ = [
    "DEFAULT_DATA_DIR", "END_REASONS", "FEATURE_NAMES", "FEATURE_SETS", "POSE_NAMES", "ROLES",
    "BadFilesError", "OutputPathError", "OutputWriteError", "check_output", "check_outputs",
    "DatasetError", "Episode", "EpisodeStore", "FeatureSet", "LoadResult", "SplitConfig",
    "UnsafePickleError", "feature_set", "find_episode_files", "load_episodes",
    "read_episode_file", "read_published_file", "restricted_loads", "split_episodes",
    "skipped_files", "summarize", "wrap_angle", "write_episode_file",
]
