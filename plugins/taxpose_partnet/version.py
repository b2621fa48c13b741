"""The partnet plugin's version, in a module of its own so that its modules can read it without importing the package."""

__version__ = "0.3.0"
