"""turbine-loc companion: onboard model-based localisation around wind turbines."""

__version__ = "0.1.0"
