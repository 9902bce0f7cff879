"""The data stage: CSV files and recordings (rosbag2, mcap, ROS 1 bags), channel specs, uniform IO records."""
from .bag_reader import list_topics, read_bag
from .channels import Channel, ChannelError, parse_channel, read_channel, write_channel
from .csv_reader import read_csv
from .dataset import IOData
from .errors import DataError
from .sources import detect, is_recording

__all__ = ["Channel", "ChannelError", "DataError", "IOData", "detect", "is_recording", "list_topics", "parse_channel",
           "read_bag", "read_channel", "read_csv", "write_channel"]
