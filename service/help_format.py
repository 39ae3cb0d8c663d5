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


class Parser(argparse.ArgumentParser):
    """An argument parser whose help shows defaults, and so do its subcommands' parsers.

    (``add_subparsers`` builds sub-parsers of the parent's class.)
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", HelpWithDefaults)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


def deprecated(new: str, action: str = "store") -> type[argparse.Action]:
    """An argparse action for an old spelling: it works, and says to use ``new`` instead.

    ``action``: ``"store"`` (takes a value) or ``"store_true"``.
    """

    class Deprecated(argparse.Action):
        def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
            if action == "store_true":
                kwargs.update(nargs=0, const=True)
            super().__init__(option_strings, dest, **kwargs)  # type: ignore[arg-type]

        def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                     values: object, option_string: str | None = None) -> None:
            import sys

            sys.stderr.write(f"note: {option_string} is deprecated and will go in a later "
                             f"release; use {new}\n")
            setattr(namespace, self.dest, True if action == "store_true" else values)

    return Deprecated
