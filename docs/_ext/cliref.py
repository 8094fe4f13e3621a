"""``.. lfmloc-cli::``: the command-line reference, generated from ``lfmloc.cli``'s parser.

Walks the :class:`argparse.ArgumentParser` that :func:`lfmloc.cli.build_parser` returns and
writes, for every command, its description, its usage line and a table of its arguments
(flags, metavariable, default, help), so the reference cannot drift from the code.
"""

from __future__ import annotations

import argparse
import importlib
import textwrap

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles

_NO_DEFAULT = (None, argparse.SUPPRESS, False)


def _escape(text: str) -> str:
    """Text for a reST table cell: literal backquotes, asterisks and bars kept as typed."""
    return (
        " ".join(str(text).split())
        .replace("\\", "\\\\")
        .replace("*", "\\*")
        .replace("`", "\\`")
        .replace("|", "\\|")
        .replace("_", "\\_")
    )


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, one-line help, parser) of every sub-command, in the parser's order."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            seen = set()
            for name, sub in action.choices.items():
                if id(sub) in seen:  # an alias
                    continue
                seen.add(id(sub))
                out.append((name, helps.get(name, ""), sub))
    return out


def _expand(text: str | None, action: argparse.Action) -> str:
    if not text:
        return ""
    params = {"default": action.default, "prog": "lfmloc", "dest": action.dest}
    if action.choices is not None:
        params["choices"] = ", ".join(map(str, action.choices))
    try:
        return text % params
    except (KeyError, TypeError, ValueError):
        return text


def _rows(parser: argparse.ArgumentParser) -> list[tuple[str, str, str]]:
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        if action.help == argparse.SUPPRESS:
            continue
        if action.option_strings:
            name = ", ".join(action.option_strings)
            if action.nargs != 0:
                metavar = action.metavar
                if metavar is None and action.choices is not None:
                    metavar = "{" + ",".join(map(str, action.choices)) + "}"
                metavar = metavar or action.dest.upper()
                if isinstance(metavar, tuple):
                    metavar = " ".join(metavar)
                name += f" {metavar}"
        else:
            name = str(action.metavar or action.dest)
        default = ""
        if action.default not in _NO_DEFAULT and action.nargs != 0:
            d = action.default
            default = " ".join(map(str, d)) if isinstance(d, list | tuple) else str(d)
        rows.append((name, default, _expand(action.help, action)))
    return rows


def _section(title: str, ident: str, body: list[str], level: str) -> list[str]:
    return [f".. _cli-{ident}:", "", title, level * len(title), "", *body, ""]


def render(parser: argparse.ArgumentParser) -> list[str]:
    """reST lines for ``parser`` and every one of its commands."""
    lines: list[str] = []
    for name, short, sub in _subcommands(parser):
        body: list[str] = []
        if short:
            body += [_escape(short), ""]
        usage = sub.format_usage().strip().removeprefix("usage: ")
        body += ["::", "", *("   " + u for u in usage.splitlines()), ""]
        if sub.description and sub.description.strip() != (short or "").strip():
            # the commands' descriptions are their modules' docstrings: reST already
            body += [*textwrap.dedent(sub.description).strip().splitlines(), ""]
        rows = _rows(sub)
        if rows:
            body += [".. list-table::", "   :header-rows: 1", "   :widths: 30 15 55", ""]
            body += ["   * - argument", "     - default", "     - what it does"]
            for flag, default, text in rows:
                body += [f"   * - ``{flag}``", f"     - {_escape(default) or ''}",
                         f"     - {_escape(text)}"]  # fmt: skip
            body.append("")
        lines += _section(f"lfmloc {name}", name, body, "-")
    return lines


class CliReference(SphinxDirective):
    """``.. lfmloc-cli:: module:function`` (the function returns the parser)."""

    required_arguments = 1
    has_content = False

    def run(self) -> list[nodes.Node]:
        module_name, func_name = self.arguments[0].split(":")
        parser = getattr(importlib.import_module(module_name), func_name)()
        container = nodes.section()
        container.document = self.state.document
        nested_parse_with_titles(self.state, StringList(render(parser), "<lfmloc-cli>"), container)
        return container.children


def setup(app):
    app.add_directive("lfmloc-cli", CliReference)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
