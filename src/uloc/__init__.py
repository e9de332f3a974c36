"""uloc: learning-based UWB localization in large, complex sites."""

__version__ = "0.1.0"
