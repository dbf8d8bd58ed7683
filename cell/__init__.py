"""The cell controller: Lie-algebra visual servoing with uncalibrated cameras (GA(2))."""

__version__ = "0.1.0"
