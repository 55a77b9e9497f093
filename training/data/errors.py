"""The one error type of the dataset readers (its own module so that every reader can import it)."""


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or malformed. The message names the file."""
