"""cosim: FMU co-simulation and model-exchange toolchain for a switched robust PI control loop
of a piezoelectric nano-positioning stage (see README.md)."""

__version__ = "0.1.0"
