"""Command-line help that shows defaults: one formatter for every ``reloc`` subcommand."""

from __future__ import annotations

import argparse


class HelpWithDefaults(argparse.RawDescriptionHelpFormatter):
    """Help that shows every optional flag's default (and keeps descriptions as written)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = not (action.default is None or action.default is False
                     or action.default == argparse.SUPPRESS or action.default == [])
        if shown and action.option_strings and not action.required and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text
