"""The exception hierarchy every deepvo command reports as a one-line error."""

from __future__ import annotations


class DeepVOError(Exception):
    """Root of every error deepvo expects and reports without a traceback."""


class InputError(DeepVOError):
    """Bad user input: a missing or malformed file, folder, option or stream."""


class ContractError(DeepVOError):
    """A model, checkpoint or graph that does not match the contract its reader expects."""


class OutputError(DeepVOError):
    """Writing an output failed part way: a full disk, an I/O error, a closed pipe, a busy output."""
