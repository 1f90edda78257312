"""Domain exceptions of comply: every error the project raises on purpose derives from one base."""


class ComplyError(Exception):
    """Base class of all comply errors."""


class ConfigError(ComplyError):
    """A configuration or scenario value is missing, of the wrong type or out of range."""


class MessageError(ComplyError):
    """A wire message could not be decoded or failed validation."""


class TransportError(ComplyError):
    """Zenoh could not be configured or reached."""


class ModelError(ComplyError):
    """A predictive model file is corrupt, incompatible or fails validation."""


class ModelFileError(ModelError):
    """A model's folder or file is refused before it is read: a symbolic link, not a regular
    file or folder, missing, or of a size its manifest (or the manifest cap) does not allow."""
