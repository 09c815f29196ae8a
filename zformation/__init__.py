"""Consensus formation control of unicycle robots over Eclipse Zenoh."""

__version__ = "0.1.0"
