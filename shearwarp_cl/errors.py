"""One exception family for everything a user can get wrong.

Every message names the offending input and says how to fix it; the CLI turns these into a
one-line error and a non-zero exit instead of a traceback.
"""


class ShearWarpError(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(ShearWarpError, ValueError):
    """A volume, file, parameter or camera that cannot be used as given."""


class DeviceError(ShearWarpError, RuntimeError):
    """No usable OpenCL platform or device, or the device cannot hold the scene."""


class ShearWarpWarning(UserWarning):
    """Something the package did that the user may not expect (data changed on loading, an
    option that has no effect); the CLI prints these as one line each."""
