"""Errors that the command line turns into one line and exit status 2."""


class ConfigError(Exception):
    """A bad configuration value: names the file (if any), the key and the problem."""

    def __init__(self, key: str, message: str, path: str | None = None):
        self.key = key
        self.message = message
        self.path = path
        super().__init__(str(self))

    def with_path(self, path: str) -> "ConfigError":
        return ConfigError(self.key, self.message, path)

    def __str__(self) -> str:
        where = f"{self.path}: " if self.path else ""
        key = f"{self.key}: " if self.key else ""
        return f"{where}{key}{self.message}"


class RunLogError(Exception):
    """An MCAP file that is not a readable zformation run log."""
