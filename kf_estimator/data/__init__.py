"""The data stage: CSV and rosbag2 readers, channel specs, uniform IO records."""
from .channels import Channel, ChannelError, parse_channel, read_channel, write_channel
from .dataset import IOData

__all__ = ["Channel", "ChannelError", "IOData", "parse_channel", "read_channel", "write_channel"]
