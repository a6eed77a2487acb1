"""What every investigation does with its tables: print them, and write them where asked."""

from __future__ import annotations

from pathlib import Path

__all__ = ["emit_markdown"]


def emit_markdown(text: str, md: Path | None) -> int:
    """Print ``text`` and, unless ``md`` is None, write it there atomically; exit status 0."""
    print(text)
    if md is not None:
        from o3d_fluidsurf.formats.atomic import write_atomic

        write_atomic(md, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return 0
