"""Errors that the command line turns into exit codes."""


class InputError(ValueError):
    """Bad input from the user: a file, a value or an option. The CLI prints it and exits 2.

    The message is one line that says what is wrong and where (file, row, column, key).
    """
