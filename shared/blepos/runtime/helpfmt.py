"""argparse help that names every default and marks required options: one look for every command."""

from __future__ import annotations

import argparse
import re

__all__ = ["DefaultsHelpFormatter", "RawDefaultsHelpFormatter"]


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """argparse's help with "(required)" after each required option and "(default: X)" after each other one.

    An option whose help names its default already (``default``/``%(default)s``) or
    whose default means "not given" (None, False) is left as it is.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if text == argparse.SUPPRESS or not action.option_strings:
            return text
        if action.required:
            return f"{text} (required)" if text else "(required)"
        if (re.search(r"default|%\(default\)", text) or action.nargs == 0
                or any(action.default is v for v in (None, False, argparse.SUPPRESS))):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class RawDefaultsHelpFormatter(DefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """:class:`DefaultsHelpFormatter` that keeps the description's own line breaks."""
