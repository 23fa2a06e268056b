"""hevmpc: optimal energy management of a parallel hybrid electric vehicle."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hevmpc")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"
