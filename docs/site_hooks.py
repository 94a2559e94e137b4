"""mkdocs hooks of the documentation site (``make docs``).

The pages show figures that live beside the runs and checkpoints that made them
(``../outputs/...``, ``../checkpoints/...``). The site takes those files in at
``_repo/<path>`` and the pages' links are rewritten to them, so a link resolves in the
repository (GitHub's view of ``docs/``) and on the site alike, and strict mode still fails on a
link to a file that does not exist.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File

_LINK = re.compile(r"\]\((\.\./(?:outputs|checkpoints)/[^)\s]+)\)")


def on_files(files, config):
    """Add every existing file outside docs/ that a page links to, as ``_repo/<path>``."""
    docs = Path(config["docs_dir"])
    for md in docs.glob("*.md"):
        for link in _LINK.findall(md.read_text()):
            src = (docs / link).resolve()
            uri = "_repo/" + link.removeprefix("../")
            if src.is_file() and files.get_file_from_path(uri) is None:
                files.append(File.generated(config, uri, abs_src_path=str(src)))
    return files


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 - the mkdocs hook signature
    """Point links to files outside docs/ at their ``_repo/`` copy."""
    return _LINK.sub(lambda m: "](" + m.group(1).replace("../", "_repo/", 1) + ")", markdown)
