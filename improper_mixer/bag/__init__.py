"""MCAP bags in the rosbag2 layout: writing, recording, replay, info and report.

``from improper_mixer.bag import BagWriter, reindex, read_messages, bag_info`` needs no rclpy
at import time; the nodes live in :mod:`improper_mixer.bag.recorder` and
:mod:`improper_mixer.bag.replay`, the command line in :mod:`improper_mixer.bag.cli`.
"""
from .reader import bag_info, match_topics, read_messages  # noqa: F401
from .writer import BagWriter, message_definition, reindex, serialize  # noqa: F401

__all__ = ['BagWriter', 'reindex', 'serialize', 'message_definition', 'bag_info',
           'read_messages', 'match_topics']
