"""Errors meant for the user."""


class UserError(Exception):
    """A problem with the user's input (a file, an argument): carries one sentence naming it and what to do."""
