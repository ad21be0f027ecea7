"""Shared foundation of the hybrid-power robot stack: messages, keys, bus, clock, config, runner, CLI."""
