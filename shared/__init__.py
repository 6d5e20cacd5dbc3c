"""What every service imports: messages + codec, bus, keys, geometry, robot model, objects."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ofa-runtime")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"
