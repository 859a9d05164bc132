"""mrm-hil: hardware-in-the-loop runtime for modular robot manipulators on CAN."""

__version__ = "0.1.0"
