"""The one exception type frepd raises for bad input: its message is one sentence that names
the file, field or element and says what to do."""


class FrepdInputError(ValueError):
    """Invalid user input (a file, a parameter, an element). ``str(err)`` is user-facing."""


def not_utf8(exc: UnicodeDecodeError) -> str:
    """The words for a file that is not UTF-8 text, to follow its name: the first bad byte
    and its offset."""
    return f"is not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})"
