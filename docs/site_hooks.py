"""mkdocs hooks of the documentation site (``make docs``).

The pages show figures that live beside the runs and checkpoints that made them
(``../outputs/...`` from ``docs/``, ``../../outputs/...`` from ``docs/studies/``). The site takes those files in at
``_repo/<path>`` and the pages' links are rewritten to them, so a link resolves in the
repository (GitHub's view of ``docs/``) and on the site alike, and strict mode still fails on a
link to a file that does not exist.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File

_LINK = re.compile(r"\]\(((?:\.\./)+)((?:outputs|checkpoints)/[^)\s]+)\)")


def _depth(src_uri: str) -> int:
    """How many folders below docs/ a page is (``studies/x.md``: 1)."""
    return src_uri.count("/")


def on_files(files, config):
    """Add every existing file outside docs/ that a page links to, as ``_repo/<path>``."""
    docs = Path(config["docs_dir"])
    for md in docs.rglob("*.md"):
        depth = _depth(md.relative_to(docs).as_posix())
        for ups, rest in _LINK.findall(md.read_text()):
            if len(ups) // 3 != depth + 1:  # not a link to the repository's root
                continue
            src = (md.parent / (ups + rest)).resolve()
            uri = "_repo/" + rest
            if src.is_file() and files.get_file_from_path(uri) is None:
                files.append(File.generated(config, uri, abs_src_path=str(src)))
    return files


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 - the mkdocs hook signature
    """Point links to files outside docs/ at their ``_repo/`` copy."""
    depth = _depth(page.file.src_uri)

    def repl(m):
        ups, rest = m.group(1), m.group(2)
        if len(ups) // 3 != depth + 1:
            return m.group(0)
        return "](" + "../" * depth + "_repo/" + rest + ")"

    return _LINK.sub(repl, markdown)


# The docstrings cross-reference in Sphinx's roles (":class:`~a.b.C`"), which mkdocstrings'
# Markdown leaves as text before the code span; the site shows the name alone (the last part
# with "~", as Sphinx does).
_ROLE = re.compile(r":(?:class|func|meth|mod|data|attr|exc|obj):<code>(~?)([^<]+)</code>")


def on_page_content(html, page, config, files):  # noqa: ARG001 - the mkdocs hook signature
    """Sphinx roles in the API pages' docstrings become plain code spans."""
    return _ROLE.sub(
        lambda m: f"<code>{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}</code>",
        html,
    )
