"""Shared foundation of the hybrid-power robot stack: messages, keys, bus, clock, config, runner, CLI.

"The thesis" throughout the code is A. Q. Al-Tameemi, "Hybrid power system design for autonomous
ground robots", master's thesis, American University of Sharjah, 2017; equation, table and section
numbers are its own.
"""
