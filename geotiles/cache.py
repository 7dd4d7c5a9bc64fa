"""On-disk tile cache: ``ROOT/PROVIDER-KEY/z/x/y``, holding only tiles that decoded.

Writes are atomic (:func:`geotiles.files.atomic_write_bytes`), so an interrupted
run never leaves a truncated tile behind. The default root is
``geotiles.files.cache_dir("tiles")``.
"""

from __future__ import annotations

from pathlib import Path

import mercantile

from .files import atomic_write_bytes


class TileCache:
    """A folder of cached tile bodies for one provider."""

    def __init__(self, root: Path, provider_key: str) -> None:
        self.root = Path(root) / provider_key

    def path(self, tile: mercantile.Tile) -> Path:
        """Where ``tile``'s body is (or would be) cached."""
        return self.root / str(tile.z) / str(tile.x) / f"{tile.y}.tile"

    def get(self, tile: mercantile.Tile) -> bytes | None:
        """The cached body of ``tile``, or None."""
        try:
            return self.path(tile).read_bytes()
        except FileNotFoundError:
            return None

    def put(self, tile: mercantile.Tile, data: bytes) -> None:
        """Cache a body that has already decoded cleanly."""
        atomic_write_bytes(self.path(tile), data)
