"""turbine-loc companion: onboard model-based localisation around wind turbines."""

from importlib.metadata import PackageNotFoundError, version

try:
    #: the installed distribution's version (pyproject.toml's ``version``), also for an editable install
    __version__ = version("turbine-loc")
except PackageNotFoundError:  # a bare source tree on sys.path, never installed
    __version__ = "0+unknown"
