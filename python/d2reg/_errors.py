"""The exceptions d2reg raises. Each is a ``d2reg.Error`` and also the built-in exception a
Python caller would catch for that kind of problem."""


class Error(Exception):
    """Every error d2reg raises."""


class ReadError(Error, OSError):
    """A point cloud or matrix file could not be read (missing, malformed: the message names
    the file, the line or byte offset, and the field)."""


class WriteError(Error, OSError):
    """A point cloud could not be written."""


class InvalidInput(Error, ValueError):
    """An argument or input cloud is unusable (wrong shape or dtype, a non-finite value, too
    few points, a degenerate cloud, an option out of range); the message names it and its
    value."""


class GpuError(Error, RuntimeError):
    """The GPU backend failed (no adapter, out of memory, device lost)."""
