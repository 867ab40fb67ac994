"""The error every bad dataset input raises."""


class DataError(ValueError):
    """A dataset that cannot be read as asked: the message names the file and, where one is at
    fault, the frame."""
