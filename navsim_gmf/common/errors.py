"""The one base class of every error a user's input can cause (bad files, configs, folders).

The command line prints these as one ``error:`` line and exits with 2 instead of a traceback
(``navsim-gmf --debug`` or ``NAVSIM_GMF_DEBUG=1`` shows it). Each concrete error also derives from
the builtin a caller would expect (``ValueError``, ``FileExistsError``, ...).
"""

from __future__ import annotations


class UserInputError(Exception):
    """Raised for a problem with what the user gave: a file, a folder, a config value."""
