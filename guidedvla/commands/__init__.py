"""Subcommands of `guidedvla`, registered through the `guidedvla.commands` entry-point group."""
