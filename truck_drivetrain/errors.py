"""The package's one exception base."""


class TruckDrivetrainError(Exception):
    """Every error the package raises on bad input derives from this; the CLI makes it exit code 2."""
