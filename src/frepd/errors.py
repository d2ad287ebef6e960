"""The one exception type frepd raises for bad input: its message is one sentence that names
the file, field or element and says what to do."""


class FrepdInputError(ValueError):
    """Invalid user input (a file, a parameter, an element). ``str(err)`` is user-facing."""
