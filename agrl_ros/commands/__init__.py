"""Subcommands of `agrl` (see agrl_ros.cli)."""
